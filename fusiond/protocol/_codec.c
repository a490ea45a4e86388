/*
 * fusiond.protocol._codec: the codec's two per-tick cases, compiled.
 *
 * `imu` decodes an imu datagram and `pose` encodes a pose datagram: the two
 * calls the daemon makes for every IMU tick (up to 4,000 a second), where the
 * Python of fusiond/protocol/codec.py cost ~8 us and ~5 us back to back and
 * two to three times that at the live pace (the whole Python path's cache is
 * cold at each tick: docs/LEARNING.md, "Cost", session 13).
 *
 * Both are *fast paths*, never the contract.  `imu` accepts only the plain
 * well-formed case:
 *
 *     a fixmap / map16 / map32 whose keys are the fixstr names v, t, dev, seq,
 *     ts, tx, n, a, g, each at most once; v = 1, t = "imu"; dev, seq, ts, tx,
 *     n non-negative MessagePack integers within their ranges (tx, n may be
 *     nil); a and g fixarrays of 3 float32 / float64 within +/- the limits;
 *     nothing after the map.
 *
 * and returns None for anything else (another type, an unknown key, an int
 * component, a NaN, a truncated or over-long datagram ...).  The caller then
 * runs the Python decoder, which decodes it or names the reason it is
 * rejected, as before.  So the compiled path changes no outcome: for every
 * datagram it accepts it builds the Imu the Python builds (the same ints,
 * the same doubles: a float32 is widened exactly, as msgpack does), and the
 * error semantics stay in one place.  tests/protocol/test_codec_compiled.py
 * checks both on fuzzed datagrams.
 *
 * `pose` packs the pose map as msgpack.Packer(use_bin_type=True) packs the
 * dict of codec._pose_map: the same keys in the same order, each integer in
 * its shortest form, each float as a float64.  Arguments it cannot take
 * exactly (an int that is not a plain int, a number float() would parse from
 * a string, an int beyond 64 bits ...) give None, and the caller runs the
 * Python.
 *
 * Pure: no clock, no I/O, no state but the Imu type given to `init`.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>
#include <structmember.h>

static PyObject *imu_type = NULL; /* fusiond.protocol.messages.Imu, set by init() */

/* ------------------------------------------------------------------------ */
/* slots dataclasses built by filling their slots
 *
 * A dataclass with slots=True whose fields are all positional __init__ arguments and that has no
 * __post_init__: its generated __init__ only stores each argument in its slot, in order.  Allocating the
 * object and filling the slots makes that object, without running the __init__ (one store per field,
 * ~0.4 us for the seven of an Imu).  slot_layout() tells whether a class is of that shape. */

#define FILL_MAX 16

/* The slot offsets of cls's fields in __init__'s order into off; the field count, or 0 when cls is not of
 * the shape above (a class not made by object.__new__, a field that is not a plain object slot of this class,
 * an init=False, keyword-only or class-variable field, a __post_init__, more than FILL_MAX fields). */
static int slot_layout(PyObject *cls, Py_ssize_t *off)
{
    if (!PyType_Check(cls))
        return 0;
    PyTypeObject *tp = (PyTypeObject *)cls;
    if (tp->tp_new != PyBaseObject_Type.tp_new || tp->tp_alloc != PyType_GenericAlloc)
        return 0;
    PyObject *args = PyObject_GetAttrString(cls, "__match_args__"); /* the positional __init__ fields, in order */
    PyObject *fields = args == NULL ? NULL : PyObject_GetAttrString(cls, "__dataclass_fields__");
    int n = 0;
    if (fields != NULL && PyTuple_Check(args) && PyDict_Check(fields) && PyTuple_GET_SIZE(args) <= FILL_MAX
        && PyDict_GET_SIZE(fields) == PyTuple_GET_SIZE(args) && !PyObject_HasAttrString(cls, "__post_init__")) {
        n = (int)PyTuple_GET_SIZE(args);
        for (int i = 0; i < n; i++) {
            PyObject *name = PyTuple_GET_ITEM(args, i);
            PyObject *d = PyUnicode_Check(name) ? PyDict_GetItemWithError(tp->tp_dict, name) : NULL; /* borrowed */
            if (d == NULL || !Py_IS_TYPE(d, &PyMemberDescr_Type)
                || ((PyMemberDescrObject *)d)->d_member->type != T_OBJECT_EX
                || (((PyMemberDescrObject *)d)->d_member->flags & READONLY)) {
                n = 0;
                break;
            }
            off[i] = ((PyMemberDescrObject *)d)->d_member->offset;
        }
    }
    Py_XDECREF(args);
    Py_XDECREF(fields);
    PyErr_Clear();
    return n;
}

/* A new instance of tp (a class slot_layout() accepted, n fields at off) holding vals (borrowed), or NULL */
static PyObject *fill(PyTypeObject *tp, const Py_ssize_t *off, int n, PyObject *const *vals)
{
    PyObject *o = tp->tp_alloc(tp, 0); /* object.__new__(cls): every slot NULL */
    if (o == NULL)
        return NULL;
    for (int i = 0; i < n; i++) /* then __init__'s self.<field> = <argument>, in order */
        *(PyObject **)((char *)o + off[i]) = Py_NewRef(vals[i]);
    return o;
}

/* The Imu's fields as the decoder builds them; imu_slots_ok 0: the class is not of the shape above with these
 * fields, and it is called instead. */
static const char *const imu_fields[7] = {"dev", "seq", "ts", "a", "g", "tx", "n"};
static Py_ssize_t imu_offset[FILL_MAX];
static int imu_slots_ok = 0;

/* ------------------------------------------------------------------------ */
/* decode */

typedef struct {
    const unsigned char *p;
    const unsigned char *end;
} Rd;

static uint64_t be(const unsigned char *p, int n)
{
    uint64_t v = 0;
    for (int i = 0; i < n; i++)
        v = (v << 8) | p[i];
    return v;
}

/* A non-negative MessagePack integer; 0 when the next item is anything else (or truncated). */
static int rd_uint(Rd *r, uint64_t *out)
{
    if (r->p >= r->end)
        return 0;
    unsigned char b = *r->p;
    int n;
    if (b <= 0x7f) {
        *out = b;
        r->p += 1;
        return 1;
    }
    switch (b) {
    case 0xcc: n = 1; break;
    case 0xcd: n = 2; break;
    case 0xce: n = 4; break;
    case 0xcf: n = 8; break;
    case 0xd0: case 0xd1: case 0xd2: case 0xd3: {
        /* a signed integer: msgpack gives a plain int either way; only a non-negative one is taken */
        int m = 1 << (b - 0xd0);
        if (r->end - r->p < 1 + m)
            return 0;
        uint64_t u = be(r->p + 1, m);
        if (u >> (8 * m - 1))
            return 0; /* negative: never in range here */
        *out = u;
        r->p += 1 + m;
        return 1;
    }
    default:
        return 0;
    }
    if (r->end - r->p < 1 + n)
        return 0;
    *out = be(r->p + 1, n);
    r->p += 1 + n;
    return 1;
}

/* A float32 or float64, widened to double (exact); 0 for anything else. */
static int rd_float(Rd *r, double *out)
{
    if (r->p >= r->end)
        return 0;
    unsigned char b = *r->p;
    if (b == 0xcb) {
        if (r->end - r->p < 9)
            return 0;
        uint64_t u = be(r->p + 1, 8);
        memcpy(out, &u, 8);
        r->p += 9;
        return 1;
    }
    if (b == 0xca) {
        if (r->end - r->p < 5)
            return 0;
        uint32_t u = (uint32_t)be(r->p + 1, 4);
        float f;
        memcpy(&f, &u, 4);
        *out = (double)f;
        r->p += 5;
        return 1;
    }
    return 0;
}

/* fixarray of 3 floats, each within [-lim, lim] (a NaN compares false: refused). */
static int rd_vec3(Rd *r, double lim, double *v)
{
    if (r->p >= r->end || *r->p != 0x93)
        return 0;
    r->p += 1;
    for (int i = 0; i < 3; i++) {
        if (!rd_float(r, &v[i]))
            return 0;
        if (!(v[i] >= -lim && v[i] <= lim))
            return 0;
    }
    return 1;
}

enum { K_V, K_T, K_DEV, K_SEQ, K_TS, K_TX, K_N, K_A, K_G };

/* The key's index, or -1 for a key this path does not take. */
static int key_of(const unsigned char *s, int n)
{
    switch (n) {
    case 1:
        switch (s[0]) {
        case 'v': return K_V;
        case 't': return K_T;
        case 'n': return K_N;
        case 'a': return K_A;
        case 'g': return K_G;
        }
        return -1;
    case 2:
        if (s[0] == 't' && s[1] == 's') return K_TS;
        if (s[0] == 't' && s[1] == 'x') return K_TX;
        return -1;
    case 3:
        if (memcmp(s, "dev", 3) == 0) return K_DEV;
        if (memcmp(s, "seq", 3) == 0) return K_SEQ;
        return -1;
    }
    return -1;
}

#define UINT32_MAX_ 4294967295ULL
#define REQUIRED ((1 << K_V) | (1 << K_T) | (1 << K_DEV) | (1 << K_SEQ) | (1 << K_TS) | (1 << K_A) | (1 << K_G))

/* imu(data, accel_max, gyro_max, version) -> Imu or None (see the module's comment). */
static PyObject *imu(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "imu(data, accel_max, gyro_max, version)");
        return NULL;
    }
    if (imu_type == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "fusiond.protocol._codec.init(Imu) was not called");
        return NULL;
    }
    PyObject *data = args[0];
    if (!PyBytes_CheckExact(data))
        Py_RETURN_NONE;
    double am = PyFloat_AsDouble(args[1]);
    double gm = PyFloat_AsDouble(args[2]);
    long version = PyLong_AsLong(args[3]);
    if (PyErr_Occurred())
        return NULL;
    Rd r = {(const unsigned char *)PyBytes_AS_STRING(data), NULL};
    r.end = r.p + PyBytes_GET_SIZE(data);
    if (r.p >= r.end)
        Py_RETURN_NONE;
    uint64_t count;
    unsigned char b = *r.p;
    if (b >= 0x80 && b <= 0x8f) {
        count = b & 0x0f;
        r.p += 1;
    } else if (b == 0xde && r.end - r.p >= 3) {
        count = be(r.p + 1, 2);
        r.p += 3;
    } else if (b == 0xdf && r.end - r.p >= 5) {
        count = be(r.p + 1, 4);
        r.p += 5;
    } else {
        Py_RETURN_NONE;
    }
    unsigned seen = 0;
    uint64_t v = 0, dev = 0, seq = 0, ts = 0, tx = 0, n = 0;
    int has_tx = 0, has_n = 0;
    double a[3], g[3];
    for (uint64_t i = 0; i < count; i++) {
        if (r.p >= r.end)
            Py_RETURN_NONE;
        unsigned char kb = *r.p;
        if (kb < 0xa0 || kb > 0xbf)
            Py_RETURN_NONE; /* not a fixstr key */
        int kl = kb & 0x1f;
        if (r.end - r.p < 1 + kl)
            Py_RETURN_NONE;
        int k = key_of(r.p + 1, kl);
        r.p += 1 + kl;
        if (k < 0 || (seen & (1u << k)))
            Py_RETURN_NONE; /* an unknown key, or a repeated one (msgpack keeps the last): the Python decides */
        seen |= 1u << k;
        switch (k) {
        case K_V:
            if (!rd_uint(&r, &v) || v != (uint64_t)version)
                Py_RETURN_NONE;
            break;
        case K_T:
            if (r.end - r.p < 4 || memcmp(r.p, "\xa3imu", 4) != 0)
                Py_RETURN_NONE;
            r.p += 4;
            break;
        case K_DEV:
            if (!rd_uint(&r, &dev) || dev > 255)
                Py_RETURN_NONE;
            break;
        case K_SEQ:
            if (!rd_uint(&r, &seq) || seq > UINT32_MAX_)
                Py_RETURN_NONE;
            break;
        case K_TS:
            if (!rd_uint(&r, &ts))
                Py_RETURN_NONE;
            break;
        case K_TX:
            if (r.p < r.end && *r.p == 0xc0) {
                r.p += 1; /* nil: as absent */
            } else {
                if (!rd_uint(&r, &tx))
                    Py_RETURN_NONE;
                has_tx = 1;
            }
            break;
        case K_N:
            if (r.p < r.end && *r.p == 0xc0) {
                r.p += 1;
            } else {
                if (!rd_uint(&r, &n) || n < 1 || n > 65535)
                    Py_RETURN_NONE;
                has_n = 1;
            }
            break;
        case K_A:
            if (!rd_vec3(&r, am, a))
                Py_RETURN_NONE;
            break;
        case K_G:
            if (!rd_vec3(&r, gm, g))
                Py_RETURN_NONE;
            break;
        }
    }
    if (r.p != r.end || (seen & REQUIRED) != REQUIRED)
        Py_RETURN_NONE; /* trailing bytes (msgpack: ExtraData), or a key missing */

    PyObject *o[7] = {NULL};
    PyObject *out = NULL;
    o[0] = PyLong_FromUnsignedLongLong(dev);
    o[1] = PyLong_FromUnsignedLongLong(seq);
    o[2] = PyLong_FromUnsignedLongLong(ts);
    o[3] = PyTuple_New(3);
    o[4] = PyTuple_New(3);
    if (o[3] != NULL && o[4] != NULL) {
        for (int i = 0; i < 3; i++) {
            PyObject *x = PyFloat_FromDouble(a[i]);
            PyObject *y = PyFloat_FromDouble(g[i]);
            if (x == NULL || y == NULL) {
                Py_XDECREF(x);
                Py_XDECREF(y);
                goto done;
            }
            PyTuple_SET_ITEM(o[3], i, x);
            PyTuple_SET_ITEM(o[4], i, y);
        }
    }
    o[5] = has_tx ? PyLong_FromUnsignedLongLong(tx) : Py_NewRef(Py_None);
    o[6] = has_n ? PyLong_FromUnsignedLongLong(n) : Py_NewRef(Py_None);
    for (int i = 0; i < 7; i++)
        if (o[i] == NULL)
            goto done;
    if (!imu_slots_ok) {
        out = PyObject_Vectorcall(imu_type, o, 7, NULL); /* Imu(dev, seq, ts, a, g, tx, n) */
        goto done;
    }
    out = fill((PyTypeObject *)imu_type, imu_offset, 7, o);
done:
    for (int i = 0; i < 7; i++)
        Py_XDECREF(o[i]);
    return out;
}

/* ------------------------------------------------------------------------ */
/* encode */

#define POSE_MAX 512 /* the largest pose map is ~230 bytes */

typedef struct {
    unsigned char b[POSE_MAX];
    size_t n;
} Wr;

static void put_be(Wr *w, uint64_t v, int n)
{
    for (int i = n - 1; i >= 0; i--)
        w->b[w->n++] = (unsigned char)(v >> (8 * i));
}

static void put_key(Wr *w, const char *s)
{
    size_t n = strlen(s);
    w->b[w->n++] = (unsigned char)(0xa0 | n);
    memcpy(w->b + w->n, s, n);
    w->n += n;
}

/* msgpack's integer forms: positive fixint, uint8/16/32/64; negative fixint, int8/16/32/64 (shortest). */
static void put_u64(Wr *w, uint64_t d)
{
    if (d < 128) {
        w->b[w->n++] = (unsigned char)d;
    } else if (d < 256) {
        w->b[w->n++] = 0xcc;
        put_be(w, d, 1);
    } else if (d < 65536) {
        w->b[w->n++] = 0xcd;
        put_be(w, d, 2);
    } else if (d < 4294967296ULL) {
        w->b[w->n++] = 0xce;
        put_be(w, d, 4);
    } else {
        w->b[w->n++] = 0xcf;
        put_be(w, d, 8);
    }
}

static void put_i64(Wr *w, long long d)
{
    if (d >= 0) {
        put_u64(w, (uint64_t)d);
    } else if (d >= -32) {
        w->b[w->n++] = (unsigned char)(signed char)d;
    } else if (d >= -128) {
        w->b[w->n++] = 0xd0;
        put_be(w, (uint64_t)d, 1);
    } else if (d >= -32768) {
        w->b[w->n++] = 0xd1;
        put_be(w, (uint64_t)d, 2);
    } else if (d >= -2147483648LL) {
        w->b[w->n++] = 0xd2;
        put_be(w, (uint64_t)d, 4);
    } else {
        w->b[w->n++] = 0xd3;
        put_be(w, (uint64_t)d, 8);
    }
}

/* A plain int (not a bool, not a subclass) packed; 0 when this path cannot take it (no exception left set). */
static int put_int(Wr *w, PyObject *o)
{
    if (!PyLong_CheckExact(o))
        return 0;
    int overflow = 0;
    long long v = PyLong_AsLongLongAndOverflow(o, &overflow);
    if (overflow > 0) {
        unsigned long long u = PyLong_AsUnsignedLongLong(o);
        if (u == (unsigned long long)-1 && PyErr_Occurred()) {
            PyErr_Clear();
            return 0; /* beyond 64 bits: the Packer raises, the Python path says so */
        }
        put_u64(w, u);
        return 1;
    }
    if (overflow < 0 || (v == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        return 0;
    }
    put_i64(w, v);
    return 1;
}

/* float(o) packed as a float64; 0 when o is neither a float nor an int (float() of anything else: the Python). */
static int put_float(Wr *w, PyObject *o)
{
    double x;
    if (PyFloat_Check(o)) { /* float and its subclasses (numpy.float64): float(o) is the same double */
        x = PyFloat_AS_DOUBLE(o);
    } else if (PyLong_CheckExact(o)) {
        x = PyLong_AsDouble(o);
        if (x == -1.0 && PyErr_Occurred()) {
            PyErr_Clear();
            return 0;
        }
    } else {
        return 0; /* numpy.float32 and the rest: float() of them is the Python's to do */
    }
    uint64_t u;
    memcpy(&u, &x, 8);
    w->b[w->n++] = 0xcb;
    put_be(w, u, 8);
    return 1;
}

/* A fixarray of the first n items of a tuple or list, each float()-ed; 0 when it cannot. */
static int put_floats(Wr *w, PyObject *seq, int n)
{
    PyObject **items;
    if (PyTuple_CheckExact(seq)) {
        if (PyTuple_GET_SIZE(seq) < n)
            return 0;
        items = &PyTuple_GET_ITEM(seq, 0);
    } else if (PyList_CheckExact(seq)) {
        if (PyList_GET_SIZE(seq) < n)
            return 0;
        items = &PyList_GET_ITEM(seq, 0);
    } else {
        return 0; /* numpy arrays and the rest: the Python indexes them */
    }
    w->b[w->n++] = (unsigned char)(0x90 | n);
    for (int i = 0; i < n; i++)
        if (!put_float(w, items[i]))
            return 0;
    return 1;
}

/*
 * pose(dev, seq, ts, imu_seq, p, q, ypr, m, lat, ps, qs, ov) -> bytes or None
 *
 * The map of codec._pose_map (tx absent): v, t, dev, seq, ts, imu_seq, p, q, ypr, m, lat, then ps, qs and ov
 * when not None.
 */
static PyObject *pose(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 13) {
        PyErr_SetString(PyExc_TypeError, "pose(version, dev, seq, ts, imu_seq, p, q, ypr, m, lat, ps, qs, ov)");
        return NULL;
    }
    PyObject *const *a = args + 1;
    int extra = (a[9] != Py_None) + (a[10] != Py_None) + (a[11] != Py_None);
    Wr w;
    w.n = 0;
    w.b[w.n++] = (unsigned char)(0x80 | (11 + extra)); /* fixmap */
    put_key(&w, "v");
    if (!put_int(&w, args[0]))
        Py_RETURN_NONE;
    put_key(&w, "t");
    put_key(&w, "pose"); /* a fixstr value, written as a key is */
    put_key(&w, "dev");
    if (!put_int(&w, a[0]))
        Py_RETURN_NONE;
    put_key(&w, "seq");
    if (!put_int(&w, a[1]))
        Py_RETURN_NONE;
    put_key(&w, "ts");
    if (!put_int(&w, a[2]))
        Py_RETURN_NONE;
    put_key(&w, "imu_seq");
    if (!put_int(&w, a[3]))
        Py_RETURN_NONE;
    put_key(&w, "p");
    if (!put_floats(&w, a[4], 3))
        Py_RETURN_NONE;
    put_key(&w, "q");
    if (!put_floats(&w, a[5], 4))
        Py_RETURN_NONE;
    put_key(&w, "ypr");
    if (!put_floats(&w, a[6], 3))
        Py_RETURN_NONE;
    put_key(&w, "m");
    if (!put_int(&w, a[7]))
        Py_RETURN_NONE;
    put_key(&w, "lat");
    if (!put_int(&w, a[8]))
        Py_RETURN_NONE;
    if (a[9] != Py_None) {
        put_key(&w, "ps");
        if (!put_float(&w, a[9]))
            Py_RETURN_NONE;
    }
    if (a[10] != Py_None) {
        put_key(&w, "qs");
        if (!put_float(&w, a[10]))
            Py_RETURN_NONE;
    }
    if (a[11] != Py_None) {
        put_key(&w, "ov");
        if (!put_int(&w, a[11]))
            Py_RETURN_NONE;
    }
    return PyBytes_FromStringAndSize((const char *)w.b, (Py_ssize_t)w.n);
}

/* init(Imu): the class `imu` builds. */
static PyObject *init(PyObject *self, PyObject *cls)
{
    (void)self;
    if (!PyType_Check(cls)) {
        PyErr_SetString(PyExc_TypeError, "init(Imu): a class");
        return NULL;
    }
    Py_XSETREF(imu_type, Py_NewRef(cls));
    int ok = slot_layout(cls, imu_offset) == 7;
    PyObject *args = ok ? PyObject_GetAttrString(cls, "__match_args__") : NULL;
    for (int i = 0; ok && i < 7; i++) /* the decoder's order */
        ok = args != NULL && PyUnicode_CompareWithASCIIString(PyTuple_GET_ITEM(args, i), imu_fields[i]) == 0;
    Py_XDECREF(args);
    PyErr_Clear();
    imu_slots_ok = ok;
    Py_RETURN_NONE;
}

/* slots_filled() -> bool: a decoded Imu is built by filling its slots (init found the class of that shape) */
static PyObject *slots_filled(PyObject *self, PyObject *unused)
{
    (void)self;
    (void)unused;
    return PyBool_FromLong(imu_slots_ok);
}

/* A Filler: called with a class's fields positionally, it builds the instance by filling its slots; called
 * any other way (keywords, defaults left out), it calls the class. */
typedef struct {
    PyObject_HEAD
    PyObject *cls;
    int n;
    Py_ssize_t off[FILL_MAX];
    vectorcallfunc vectorcall;
} Filler;

static PyObject *filler_vectorcall(PyObject *self, PyObject *const *args, size_t nargsf, PyObject *kwnames)
{
    Filler *f = (Filler *)self;
    if (kwnames != NULL || PyVectorcall_NARGS(nargsf) != f->n)
        return PyObject_Vectorcall(f->cls, args, nargsf, kwnames);
    return fill((PyTypeObject *)f->cls, f->off, f->n, args);
}

static void filler_dealloc(PyObject *self)
{
    Py_XDECREF(((Filler *)self)->cls);
    Py_TYPE(self)->tp_free(self);
}

static PyObject *filler_repr(PyObject *self)
{
    return PyUnicode_FromFormat("<slot filler of %R>", ((Filler *)self)->cls);
}

static PyTypeObject FillerType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "fusiond.protocol._codec.Filler",
    .tp_basicsize = sizeof(Filler),
    .tp_dealloc = filler_dealloc,
    .tp_vectorcall_offset = offsetof(Filler, vectorcall),
    .tp_call = PyVectorcall_Call,
    .tp_repr = filler_repr,
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_VECTORCALL,
    .tp_doc = "cls(*fields) by filling its slots (fusiond.protocol._codec.filler).",
};

/* filler(cls) -> a Filler of cls, or cls itself when it is not a slots dataclass of the shape slot_layout takes */
static PyObject *filler(PyObject *self, PyObject *cls)
{
    (void)self;
    Py_ssize_t off[FILL_MAX];
    int n = slot_layout(cls, off);
    if (n == 0)
        return Py_NewRef(cls);
    Filler *f = PyObject_New(Filler, &FillerType);
    if (f == NULL)
        return NULL;
    f->cls = Py_NewRef(cls);
    f->n = n;
    memcpy(f->off, off, sizeof off);
    f->vectorcall = filler_vectorcall;
    return (PyObject *)f;
}

static PyMethodDef methods[] = {
    {"imu", (PyCFunction)(void (*)(void))imu, METH_FASTCALL,
     "imu(data, accel_max, gyro_max, version) -> Imu or None: a plain well-formed imu datagram decoded, "
     "None for anything else (the Python decoder's to decide)."},
    {"pose", (PyCFunction)(void (*)(void))pose, METH_FASTCALL,
     "pose(version, dev, seq, ts, imu_seq, p, q, ypr, m, lat, ps, qs, ov) -> bytes or None: the pose datagram "
     "msgpack packs from codec._pose_map, None when an argument is not what this path takes."},
    {"init", init, METH_O, "init(Imu): the message class imu() builds."},
    {"filler", filler, METH_O,
     "filler(cls): a callable building cls(*fields) by filling its slots (a slots dataclass whose fields are "
     "all positional and with no __post_init__), or cls itself for any other class."},
    {"slots_filled", slots_filled, METH_NOARGS,
     "slots_filled() -> bool: imu() fills the Imu's slots rather than calling the class (init found it a "
     "slots dataclass of the seven fields)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_codec",
                                    "The codec's per-tick cases compiled (fusiond/protocol/_codec.c).", -1, methods,
                                    NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__codec(void)
{
    if (PyType_Ready(&FillerType) < 0)
        return NULL;
    return PyModule_Create(&module);
}
