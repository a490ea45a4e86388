"""Socket helpers of the daemon: binding UDP, reading the ingest socket, the kernel's receive time, error names,
the reader registration."""

from __future__ import annotations

import errno
import os
import socket
import struct

from fusiond.protocol.limits import MAX_DATAGRAM
from fusiond.validate import parse_hostport

_RECV_BYTES = MAX_DATAGRAM + 1  # a longer datagram is still seen (and rejected) as too_large

_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux: the kernel's receive time with each datagram
_ANC_BYTES = socket.CMSG_SPACE(16)

try:  # recvmmsg: a wakeup's datagrams in one system call (fusiond/service/_udp.c)
    from fusiond.service import _udp

    if _udp.RECV_BYTES != _RECV_BYTES:  # built against another MAX_DATAGRAM: not used
        _udp = None
except ImportError:  # not built, or not Linux: the recvmsg loop, the same datagrams
    _udp = None
if os.environ.get("FUSIOND_PURE_PYTHON"):  # the Python alone, as for the estimator's kernels
    _udp = None


def compiled() -> bool:
    """True when the ingest socket is read with the compiled recvmmsg (built, and ``FUSIOND_PURE_PYTHON`` not set)."""
    return _udp is not None


def _kernel_us(anc, default):
    """The SO_TIMESTAMPNS receive time in ``recvmsg`` ancillary data, us; ``default`` when absent."""
    for level, kind, cdata in anc:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(cdata) >= 16:
            sec, nsec = struct.unpack_from("qq", cdata)
            return sec * 1_000_000 + nsec // 1000
    return default


def recv_batch_py(sock: socket.socket, n: int) -> list:
    """Up to ``n`` waiting datagrams of ``sock``, each ``(data, addr, kernel_us or None)``; fewer when it is read empty.

    The Python reference of ``_udp.recv_batch`` (one ``recvmsg`` per datagram).  An error before the first
    datagram is raised (``OSError``); one after it ends the batch, and the next read reports it.
    """
    out = []
    while len(out) < n:
        try:
            data, anc, _flags, addr = sock.recvmsg(_RECV_BYTES, _ANC_BYTES)
        except (BlockingIOError, InterruptedError):
            break
        except OSError:
            if out:
                break
            raise
        out.append((data, addr, _kernel_us(anc, None)))
    return out


def batch_reader(sock: socket.socket):
    """``read(n)``: up to ``n`` waiting datagrams of ``sock`` (see :func:`recv_batch_py`), compiled when built."""
    if _udp is not None and sock.family in (socket.AF_INET, socket.AF_INET6):
        recv, fd = _udp.recv_batch, sock.fileno()
        return lambda n: recv(fd, n)
    return lambda n: recv_batch_py(sock, n)


def _bind_udp(listen: str, rcvbuf: int | None = None) -> tuple[socket.socket, int | None]:
    host, port = parse_hostport(listen)
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM, flags=socket.AI_PASSIVE)
    family, _, _, _, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
    granted = None
    try:
        if family == socket.AF_INET6:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)  # accept IPv4-mapped too
        if rcvbuf:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
            try:  # the ingest socket: the kernel's receive time with each datagram (overload detection)
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            except OSError:
                pass  # not Linux: datagrams taken in a batch are timed when read
        sock.setblocking(False)
        sock.bind(addr)
    except OSError:
        sock.close()
        raise
    return sock, granted


def _is_loopback_host(host: str) -> bool:
    import ipaddress

    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _errname(exc: OSError) -> str:
    if isinstance(exc, ConnectionRefusedError):
        return "refused"
    if isinstance(exc, BlockingIOError):
        return "would_block"
    return errno.errorcode.get(exc.errno or 0, type(exc).__name__).lower()


class _Reader:
    """The ingest socket's reader registration, closed like a transport at shutdown."""

    def __init__(self, loop, sock: socket.socket) -> None:
        self._loop, self._sock = loop, sock

    def close(self) -> None:
        try:
            self._loop.remove_reader(self._sock.fileno())
        except (ValueError, OSError):
            pass
        self._sock.close()


def _sockname(sock: socket.socket | None) -> str | None:
    """``HOST:PORT`` a socket is bound to (``[v6]:PORT`` for IPv6), None when closed."""
    if sock is None or sock.fileno() < 0:
        return None
    host, port = sock.getsockname()[:2]
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
