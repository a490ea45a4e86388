"""The publish socket's return-address check: no pose stream to an address that did not prove it asked.

UDP source addresses are not authenticated, so without a check one ~15-byte ``sub`` forged
with a victim's address makes the daemon send it 200 poses a second for the 5 s lease (an
amplification of several thousand).  As DTLS's HelloVerifyRequest and QUIC's Retry do, the
first ``sub`` from an address gets only an ``ack`` with ``lease_s`` 0 and a cookie ``ck``;
the lease starts when a ``sub`` echoes that cookie, which only the real owner of the
address can have read.  Until then the daemon sends no more bytes than it received: a
cookie-less ``sub`` shorter than the answer gets no answer at all (clients pad their first
``sub`` with the optional key ``pad``).

The cookie is ``HMAC-SHA256(key, host | port | window)`` truncated to :data:`COOKIE_BYTES`,
with a random key per process and ``window = now // window_us``; the current and the
previous window are accepted.  The daemon keeps no state per address, and a restarted
daemon (new key) simply answers the next renewal with a new cookie.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import os

COOKIE_BYTES = 16
WINDOW_US = 20_000_000  # a cookie lives 20-40 s; clients renew every second and echo the newest


def _is_loopback(host: str) -> bool:
    try:
        ip = ipaddress.ip_address(host.split("%", 1)[0])
    except ValueError:
        return False
    mapped = getattr(ip, "ipv4_mapped", None)
    return (mapped or ip).is_loopback


class ReturnCheck:
    """Mints and checks return-address cookies (no state per address).

    Parameters
    ----------
    required : bool
        ``[publish] require_cookie``: a lease needs a valid echoed cookie.  False: any
        ``sub`` starts a lease (protocol v1 before the check; the acks still carry a cookie).
    exempt_loopback : bool
        ``[publish] cookie_exempt_loopback``: clients on loopback need no cookie.
    key : bytes, optional
        HMAC key; default 32 random bytes (per process).
    window_us : int
        Cookie window, us; the current and the previous window are accepted.
    """

    def __init__(self, required: bool = True, exempt_loopback: bool = True, key: bytes | None = None,
                 window_us: int = WINDOW_US) -> None:
        self.required = required
        self.exempt_loopback = exempt_loopback
        self._key = os.urandom(32) if key is None else key
        self.window_us = window_us
        self.counts = {"challenged": 0, "validated": 0, "too_short": 0, "bad_cookie": 0, "unsub_refused": 0}

    def cookie(self, addr, now_us: int, window: int | None = None) -> bytes:
        """The cookie of ``addr`` (``(host, port, ...)``) at ``now_us`` (daemon clock, us)."""
        w = now_us // self.window_us if window is None else window
        msg = f"{addr[0]}|{addr[1]}|{w}".encode()
        return hmac.new(self._key, msg, hashlib.sha256).digest()[:COOKIE_BYTES]

    def valid(self, addr, ck: bytes | None, now_us: int) -> bool:
        """Whether ``ck`` is the cookie of ``addr`` in the current or the previous window."""
        if not ck or len(ck) != COOKIE_BYTES:
            return False
        w = now_us // self.window_us
        return hmac.compare_digest(ck, self.cookie(addr, now_us, w)) or \
            hmac.compare_digest(ck, self.cookie(addr, now_us, w - 1))

    def needs_proof(self, host: str) -> bool:
        """Whether a ``sub`` from ``host`` must echo a cookie before poses flow to it."""
        return self.required and not (self.exempt_loopback and _is_loopback(host))

    def admit(self, addr, ck: bytes | None, now_us: int) -> bool:
        """True when a ``sub`` from ``addr`` carrying ``ck`` may start or renew a lease (counted)."""
        if self.valid(addr, ck, now_us):
            self.counts["validated"] += 1
            return True
        if not self.needs_proof(addr[0]):
            return True
        self.counts["challenged" if not ck else "bad_cookie"] += 1
        return False

    def too_short(self) -> bool:
        """Count a cookie-less ``sub`` too short to answer; True the first time (to log it once)."""
        self.counts["too_short"] += 1
        return self.counts["too_short"] == 1

    def status(self) -> dict:
        """``{"required", "exempt_loopback", "challenged", "validated", "too_short", "bad_cookie", "unsub_refused"}``."""
        return {"required": self.required, "exempt_loopback": self.exempt_loopback, **self.counts}
