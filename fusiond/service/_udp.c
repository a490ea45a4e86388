/*
 * fusiond.service._udp: the ingest socket read in one system call per wakeup.
 *
 * `recv_batch(fd, n)` reads up to n waiting datagrams with recvmmsg(2) and
 * returns them as the Python loop over socket.recvmsg did (fusiond/service/
 * net.py, `recv_batch_py`): a list of (data, addr, kernel_us), with
 *
 *     data       the payload, at most RECV_BYTES (MAX_DATAGRAM + 1, so a longer
 *                datagram is still seen, and rejected, as too long);
 *     addr       the sender as the socket module gives it: (host, port) for IPv4,
 *                (host, port, flowinfo, scope_id) for IPv6;
 *     kernel_us  the kernel's receive time (SO_TIMESTAMPNS), us since the epoch,
 *                or None when the kernel gave none.
 *
 * An empty list when nothing waits (EAGAIN); a list shorter than n means the
 * socket was read empty.  Any other error before the first datagram raises
 * OSError, as recvmsg does.
 *
 * Why: at 4 styluses x 1 kHz the Python loop made one recvmsg call per datagram
 * plus one that failed with EAGAIN per wakeup, ~12 us each at the live pace on
 * the 2-core AMD EPYC (the system call, the ancillary data's tuples, the
 * exception): about 7 % of a core.  One recvmmsg reads the whole wakeup.
 *
 * I/O only (no decoding): the shell's, never the core's.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <arpa/inet.h>
#include <errno.h>
#include <netinet/in.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#define RECV_BYTES (1200 + 1) /* fusiond.protocol.limits.MAX_DATAGRAM + 1, checked at import by net.py */
#define VLEN 64               /* datagrams per recvmmsg call; more are read in further calls */
#define CTRL_BYTES 64         /* CMSG_SPACE(sizeof(struct timespec)) with room */

static unsigned char bufs[VLEN][RECV_BYTES];
static unsigned char ctrls[VLEN][CTRL_BYTES];
static struct sockaddr_storage addrs[VLEN];
static struct iovec iov[VLEN];
static struct mmsghdr msgs[VLEN]; /* pointing at the buffers above once (PyInit__udp); the lengths reset per call */

/* (host, port) / (host, port, flowinfo, scope_id) of a sender, as socket.recvmsg gives it. */
static PyObject *address(const struct sockaddr_storage *ss, socklen_t len)
{
    char host[INET6_ADDRSTRLEN];
    if (ss->ss_family == AF_INET && len >= (socklen_t)sizeof(struct sockaddr_in)) {
        const struct sockaddr_in *a = (const struct sockaddr_in *)ss;
        if (inet_ntop(AF_INET, &a->sin_addr, host, sizeof host) == NULL)
            return PyErr_SetFromErrno(PyExc_OSError);
        return Py_BuildValue("(si)", host, (int)ntohs(a->sin_port));
    }
    if (ss->ss_family == AF_INET6 && len >= (socklen_t)sizeof(struct sockaddr_in6)) {
        const struct sockaddr_in6 *a = (const struct sockaddr_in6 *)ss;
        if (inet_ntop(AF_INET6, &a->sin6_addr, host, sizeof host) == NULL)
            return PyErr_SetFromErrno(PyExc_OSError);
        return Py_BuildValue("(siII)", host, (int)ntohs(a->sin6_port), (unsigned int)ntohl(a->sin6_flowinfo),
                             (unsigned int)a->sin6_scope_id);
    }
    Py_RETURN_NONE; /* no address (not a UDP socket of ours) */
}

/* The SO_TIMESTAMPNS time of a message, us, as a Python int; None when absent. */
static PyObject *kernel_us(struct msghdr *h)
{
    for (struct cmsghdr *c = CMSG_FIRSTHDR(h); c != NULL; c = CMSG_NXTHDR(h, c)) {
        if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SO_TIMESTAMPNS &&
            c->cmsg_len >= CMSG_LEN(sizeof(struct timespec))) {
            struct timespec ts;
            memcpy(&ts, CMSG_DATA(c), sizeof ts);
            return PyLong_FromLongLong((long long)ts.tv_sec * 1000000LL + (long long)ts.tv_nsec / 1000);
        }
    }
    Py_RETURN_NONE;
}

/* recv_batch(fd, n) -> list of (data, addr, kernel_us or None), at most n (see the module's comment). */
static PyObject *recv_batch(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "recv_batch(fd, n)");
        return NULL;
    }
    int fd = (int)PyLong_AsLong(args[0]);
    Py_ssize_t want = PyLong_AsSsize_t(args[1]);
    if (PyErr_Occurred())
        return NULL;
    PyObject *out = PyList_New(0);
    if (out == NULL)
        return NULL;
    while (PyList_GET_SIZE(out) < want) {
        Py_ssize_t left = want - PyList_GET_SIZE(out);
        unsigned int vlen = left < VLEN ? (unsigned int)left : VLEN;
        for (unsigned int i = 0; i < vlen; i++) { /* what the kernel rewrote last time */
            msgs[i].msg_hdr.msg_namelen = sizeof addrs[i];
            msgs[i].msg_hdr.msg_controllen = CTRL_BYTES;
            msgs[i].msg_hdr.msg_flags = 0;
        }
        /* the GIL is kept: MSG_DONTWAIT never blocks, and it guards the static buffers */
        int got = recvmmsg(fd, msgs, vlen, MSG_DONTWAIT, NULL);
        if (got < 0) {
            if (errno == EINTR)
                continue;
            if (errno == EAGAIN || errno == EWOULDBLOCK || PyList_GET_SIZE(out) > 0)
                break; /* drained (an error after some datagrams is reported on the next call) */
            Py_DECREF(out);
            return PyErr_SetFromErrno(PyExc_OSError);
        }
        for (int i = 0; i < got; i++) {
            size_t len = msgs[i].msg_len < RECV_BYTES ? msgs[i].msg_len : RECV_BYTES;
            PyObject *data = PyBytes_FromStringAndSize((const char *)bufs[i], (Py_ssize_t)len);
            PyObject *addr = data ? address(&addrs[i], msgs[i].msg_hdr.msg_namelen) : NULL;
            PyObject *t = addr ? kernel_us(&msgs[i].msg_hdr) : NULL;
            PyObject *item = t ? PyTuple_Pack(3, data, addr, t) : NULL;
            Py_XDECREF(data);
            Py_XDECREF(addr);
            Py_XDECREF(t);
            if (item == NULL || PyList_Append(out, item) < 0) {
                Py_XDECREF(item);
                Py_DECREF(out);
                return NULL;
            }
            Py_DECREF(item);
        }
        if ((unsigned int)got < vlen)
            break; /* read empty */
    }
    return out;
}

static PyMethodDef methods[] = {
    {"recv_batch", (PyCFunction)(void (*)(void))recv_batch, METH_FASTCALL,
     "recv_batch(fd, n) -> list of (data, addr, kernel_us or None): up to n waiting datagrams in one recvmmsg; "
     "shorter than n when the socket was read empty."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_udp",
                                    "The ingest socket read in one system call per wakeup (fusiond/service/_udp.c).",
                                    -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__udp(void)
{
    for (int i = 0; i < VLEN; i++) {
        iov[i].iov_base = bufs[i];
        iov[i].iov_len = RECV_BYTES;
        memset(&msgs[i], 0, sizeof msgs[i]);
        msgs[i].msg_hdr.msg_name = &addrs[i];
        msgs[i].msg_hdr.msg_iov = &iov[i];
        msgs[i].msg_hdr.msg_iovlen = 1;
        msgs[i].msg_hdr.msg_control = ctrls[i];
    }
    PyObject *m = PyModule_Create(&module);
    if (m != NULL && PyModule_AddIntConstant(m, "RECV_BYTES", RECV_BYTES) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
