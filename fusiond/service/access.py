"""Who may talk to the daemon: sender allowlists and subscription leases (pure, no clock read).

These are decisions, not I/O: the asyncio shell asks them with the source address
and the time it read once per datagram (``now_us``, daemon clock, microseconds).

What this protects against, and what it does not, is written out in ``docs/DEPLOY.md``:
an allowlist filters on the UDP source address, which anyone on the same LAN segment
can forge.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from fusiond.protocol.limits import LEASE_S

Address = tuple  # (host, port) or (host, port, flowinfo, scope_id)


class AllowList:
    """A set of IP networks and a cached membership test.

    Parameters
    ----------
    networks : iterable of str
        ``"192.168.1.0/24"``, ``"10.0.0.7"``, ``"::1/128"``; already validated by the config.
    cache_size : int
        Hosts remembered (a flood of forged sources cannot grow memory beyond it).
    """

    __slots__ = ("networks", "_cache", "_cache_size")

    def __init__(self, networks, cache_size: int = 1024) -> None:
        self.networks = tuple(ipaddress.ip_network(n, strict=False) for n in networks)
        self._cache: dict[str, bool] = {}
        self._cache_size = cache_size

    def allows(self, host: str) -> bool:
        """True when ``host`` (the text form of a source address) is in one of the networks."""
        hit = self._cache.get(host)
        if hit is not None:
            return hit
        try:
            ip = ipaddress.ip_address(host.split("%", 1)[0])
        except ValueError:
            ok = False
        else:
            if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
                ip = ip.ipv4_mapped  # ::ffff:a.b.c.d from a dual-stack socket
            ok = any(ip.version == n.version and ip in n for n in self.networks)
        if len(self._cache) >= self._cache_size:
            self._cache.clear()
        self._cache[host] = ok
        return ok


class SenderPolicy:
    """Per-stream sender allowlists for the ingest socket.

    Parameters
    ----------
    imu, dmp, pos : iterable of str
        Networks allowed to send that stream.

    Notes
    -----
    The shell first asks :meth:`may_send_any` (before decoding: a source allowed
    for no stream is refused without paying for the decode), then
    :meth:`may_send` for the decoded stream.
    """

    def __init__(self, imu, dmp, pos) -> None:
        self.by_stream = {"imu": AllowList(imu), "dmp": AllowList(dmp), "pos": AllowList(pos)}
        self._any = AllowList([str(n) for a in self.by_stream.values() for n in a.networks])

    def may_send_any(self, host: str) -> bool:
        """True when ``host`` may send at least one sensor stream."""
        return self._any.allows(host)

    def may_send(self, stream: str, host: str) -> bool:
        """True when ``host`` may send ``stream`` ("imu", "dmp" or "pos")."""
        return self.by_stream[stream].allows(host)


@dataclass(slots=True)
class Lease:
    """One subscription: client address, stylus filter (None: all) and expiry (daemon clock, us)."""

    addr: Address
    dev: int | None
    expires_us: int


class LeaseTable:
    """Subscriptions with a lease, capped in number; pure (every call takes ``now_us``).

    A client (one source address) may hold one lease per ``dev`` filter (``None`` for
    all styluses); a ``sub`` renews it for :data:`fusiond.protocol.limits.LEASE_S` s, an
    ``unsub`` ends the sender's leases at once (all of them when its ``dev`` is nil,
    else the one for that ``dev``).  The cap counts distinct client addresses.

    Parameters
    ----------
    max_subscribers : int
        Largest number of distinct client addresses.
    lease_us : int
        Lease length, microseconds.

    Notes
    -----
    The publish path calls :meth:`targets` once per pose; it returns a cached
    tuple, rebuilt only when a lease is added, removed or expires, and
    :meth:`expire` is O(1) until the earliest expiry is due.
    """

    def __init__(self, max_subscribers: int = 16, lease_us: int = LEASE_S * 1_000_000) -> None:
        self.max_subscribers = max_subscribers
        self.lease_us = lease_us
        self._leases: dict[tuple[Address, int | None], Lease] = {}
        self._targets: dict[int, tuple[Address, ...]] = {}
        self._next_expiry = 2**63

    def __len__(self) -> int:
        """Number of distinct subscribed client addresses."""
        return len({addr for addr, _ in self._leases})

    def subscribe(self, addr: Address, dev: int | None, now_us: int) -> str | None:
        """Add or renew a lease; returns None when granted, else the refusal reason.

        Returns
        -------
        str or None
            ``"too_many_subscribers"`` when ``addr`` is a new client and the cap is reached.
        """
        self.expire(now_us)
        key = (addr, dev)
        lease = self._leases.get(key)
        expires = now_us + self.lease_us  # lease ends lease_s after the latest sub
        if lease is not None:
            lease.expires_us = expires
        else:
            if not any(a == addr for a, _ in self._leases) and len(self) >= self.max_subscribers:
                return "too_many_subscribers"
            self._leases[key] = Lease(addr, dev, expires)
            self._targets.clear()
        self._next_expiry = min(self._next_expiry, expires)
        return None

    def unsubscribe(self, addr: Address, dev: int | None = None) -> int:
        """End ``addr``'s leases (all when ``dev`` is None); returns how many ended."""
        keys = [k for k in self._leases if k[0] == addr and (dev is None or k[1] == dev)]
        for k in keys:
            del self._leases[k]
        if keys:
            self._targets.clear()
        return len(keys)

    def expire(self, now_us: int) -> int:
        """Drop leases whose expiry is at or before ``now_us``; returns how many."""
        if now_us < self._next_expiry:
            return 0
        dead = [k for k, lease in self._leases.items() if lease.expires_us <= now_us]
        for k in dead:
            del self._leases[k]
        self._next_expiry = min((lease.expires_us for lease in self._leases.values()), default=2**63)
        if dead:
            self._targets.clear()
        return len(dead)

    def retain(self, keep) -> int:
        """Drop leases whose address ``keep(addr)`` rejects (after an allowlist reload)."""
        dead = [k for k in self._leases if not keep(k[0])]
        for k in dead:
            del self._leases[k]
        if dead:
            self._targets.clear()
        return len(dead)

    def targets(self, dev: int) -> tuple[Address, ...]:
        """Addresses that receive poses of stylus ``dev`` (each once)."""
        t = self._targets.get(dev)
        if t is None:
            seen: dict[Address, None] = {}
            for (addr, d) in self._leases:
                if d is None or d == dev:
                    seen[addr] = None
            t = self._targets[dev] = tuple(seen)
        return t

    def leases(self) -> list[Lease]:
        """A snapshot of the current leases (for the status document)."""
        return list(self._leases.values())
