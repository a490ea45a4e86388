"""The daemon's configuration tree: one frozen dataclass per table of its TOML file, each field with its check.

:class:`DaemonConfig` is everything ``fusiond run`` needs; each of its sections (:class:`IngestConfig`,
:class:`PublishConfig`, :class:`StatusConfig`, :class:`ModelDirConfig`, :class:`CoreConfig`,
:class:`RecordConfig`, :class:`FoxgloveConfig`, :class:`LogConfig`) is one table of the file.  Every key has a
default.  A field whose value needs more than its type carries its check (``metadata=check(...)``,
:mod:`fusiond.validate`): one of the value parsers below, which raise ``ValueError`` with the reason.  Reading
a file into this tree (types, those checks, the errors naming file and key, the command-line overrides) is
:mod:`fusiond.service.config_load`.

The ``[fusion]``, ``[clock]`` and ``[limits]`` tables are held as validated ``(key, value)`` pairs for the
core's ``FusionConfig`` and ``ClockConfig`` (:mod:`fusiond.core.clock`, the alignment of the controllers'
clocks) and for :class:`fusiond.protocol.limits.Limits`, which :class:`DaemonConfig` builds on demand.
"""

from __future__ import annotations

import ipaddress
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fusiond.validate import check, parse_hostport

DEFAULT_INGEST = "0.0.0.0:47800"
DEFAULT_PUBLISH = "0.0.0.0:47810"
LOOPBACK_NETS = ("127.0.0.0/8", "::1/128")
LOG_LEVELS = ("debug", "info", "warning", "error", "critical")
MiB = 1 << 20


# ----------------------------------------------------------------------------
# value parsers (raise ValueError with the reason)


def parse_network(text: str) -> ipaddress.IPv4Network | ipaddress.IPv6Network:
    """An address (``192.168.1.7``) or network (``192.168.1.0/24``); ``"any"`` is 0.0.0.0/0.

    Raises
    ------
    ValueError
        When the text is neither.
    """
    try:
        return ipaddress.ip_network(text, strict=False)
    except ValueError:
        raise ValueError(f"{text!r} is not an IP address or network (e.g. '192.168.1.0/24')") from None


def _networks(value: tuple[str, ...]) -> tuple[str, ...]:
    out = []
    for item in value:
        if item == "any":
            out += ["0.0.0.0/0", "::/0"]
        else:
            out.append(str(parse_network(item)))
    return tuple(out)


def _hostport(value: str) -> str:
    parse_hostport(value)
    return value


def _log_level(value: str) -> str:
    v = value.lower()
    if v not in LOG_LEVELS:
        raise ValueError(f"must be one of {', '.join(LOG_LEVELS)}, got {value!r}")
    return v


def _positive(value: int) -> int:
    if value < 1:
        raise ValueError(f"must be >= 1, got {value}")
    return value


def _non_negative(value):
    if isinstance(value, bool) or value < 0:
        raise ValueError(f"must be >= 0, got {value!r}")
    return value


CORE_KINDS = ("fusion", "hold")


def _core_kind(value: str) -> str:
    if value not in CORE_KINDS:
        raise ValueError(f"must be one of {', '.join(CORE_KINDS)}, got {value!r}")
    return value


def _dev(value: int | None) -> int | None:
    if value is not None and not 0 <= value <= 255:
        raise ValueError(f"dev must be in 0..255, got {value}")
    return value


# ----------------------------------------------------------------------------
# the tree


@dataclass(frozen=True)
class AllowConfig:
    """Controllers allowed to send each sensor stream (addresses or networks; ``"any"``).

    ``None`` (the key is absent) means loopback only; the daemon warns at start when it
    listens on a non-loopback address with no allowlist at all.
    """

    imu: tuple[str, ...] | None = field(default=None, metadata=check(_networks))
    dmp: tuple[str, ...] | None = field(default=None, metadata=check(_networks))
    pos: tuple[str, ...] | None = field(default=None, metadata=check(_networks))

    @property
    def configured(self) -> bool:
        """True when at least one stream has an explicit allowlist."""
        return any(v is not None for v in (self.imu, self.dmp, self.pos))

    def networks(self, stream: str) -> tuple[str, ...]:
        """The effective networks of ``stream`` (loopback when not configured)."""
        v = getattr(self, stream)
        return LOOPBACK_NETS if v is None else v


@dataclass(frozen=True)
class IngestConfig:
    """The sensor ingest socket.

    Attributes
    ----------
    listen : str
        ``HOST:PORT`` to bind (UDP).
    rcvbuf_bytes : int
        SO_RCVBUF asked for, bytes (the kernel may grant less; the daemon logs it).
    batch_max : int
        Most datagrams handled in one core call: when datagrams are already waiting in
        the socket, up to this many are taken at once and their cell calls batched
        across styluses (1: one datagram per call).  The first datagram's pose waits
        for the whole batch, so this bounds the added latency (measured against the
        batch size in docs/LEARNING.md, ``bench/daemon.py`` with ``[ingest] batch_max``).
    max_imu_age_ms : float
        Graceful overload: when a batch fills up, everything waiting in the socket (up to
        ``drain_max`` datagrams) is taken, and when a stylus's oldest waiting IMU sample
        arrived (kernel receive time) more than this long ago, every stylus has its waiting
        samples merged into one tick (:mod:`fusiond.core.overload`; the pose carries ``ov``),
        instead of queued into poses that grow ever older.  A pose under overload is about
        this plus one wakeup old.  0 turns it off.
    drain_max : int
        Most datagrams taken in one go when overloaded.
    coalesce_us : int
        Dense traffic only: when the previous wakeup emptied the socket less than
        ``2 coalesce_us`` ago, the loop waits this long before reading, so that one wakeup
        takes the datagrams of several styluses (a batch) instead of one each.  A wakeup has a
        fixed cost (on a virtual machine, much of a datagram's); this trades it for at most
        ``coalesce_us`` of added latency, and only when datagrams come faster than one every
        ``2 coalesce_us`` (1 stylus at 200 Hz never waits).  0 turns it off.  Measured:
        docs/DEPLOY.md, "Ingest: batching and coalescing".
    allow : AllowConfig
        Per-stream sender allowlists.
    """

    listen: str = field(default=DEFAULT_INGEST, metadata=check(_hostport))
    rcvbuf_bytes: int = field(default=4 * MiB, metadata=check(_positive))
    batch_max: int = field(default=4, metadata=check(_positive))
    max_imu_age_ms: float = field(default=5.0, metadata=check(_non_negative))
    drain_max: int = field(default=1024, metadata=check(_positive))
    coalesce_us: int = field(default=300, metadata=check(_non_negative))
    allow: AllowConfig = AllowConfig()


@dataclass(frozen=True)
class StaticDestination:
    """A destination that receives poses without subscribing (e.g. a haptic controller).

    Attributes
    ----------
    address : str
        ``HOST:PORT`` (UDP).
    dev : int or None
        Only this stylus, or all styluses when None.
    """

    address: str = field(default="", metadata=check(_hostport))
    dev: int | None = field(default=None, metadata=check(_dev))


@dataclass(frozen=True)
class PublishConfig:
    """The pose publishing socket and who may subscribe.

    Attributes
    ----------
    listen : str
        ``HOST:PORT`` to bind (UDP); poses are sent from it and ``sub`` is received on it.
    clients : tuple of str
        Networks allowed to subscribe (default loopback).
    max_subscribers : int
        Cap on simultaneous subscribers (distinct client addresses).
    static : tuple of StaticDestination
        Destinations that always receive poses (``"HOST:PORT"`` strings or tables).
    require_cookie : bool
        A ``sub`` starts a lease only once it echoes the return-address cookie of the
        daemon's ``ack`` (no amplification by forged source addresses;
        :mod:`fusiond.service.cookies`). False: any allowed ``sub`` starts a lease (clients
        older than the check).
    cookie_exempt_loopback : bool
        Clients on loopback need no cookie (they cannot be forged from the network).
    """

    listen: str = field(default=DEFAULT_PUBLISH, metadata=check(_hostport))
    clients: tuple[str, ...] = field(default=LOOPBACK_NETS, metadata=check(_networks))
    max_subscribers: int = field(default=16, metadata=check(_positive))
    static: tuple[StaticDestination, ...] = ()
    require_cookie: bool = True
    cookie_exempt_loopback: bool = True


@dataclass(frozen=True)
class StatusConfig:
    """The AF_UNIX status socket; ``socket`` None: ``$RUNTIME_DIRECTORY/status.sock``, else ``/run/fusiond/status.sock``."""

    socket: str | None = None


@dataclass(frozen=True)
class ModelDirConfig:
    """``[model]``: where the ONNX cells are; ``dir`` None: the repository's ``models/``.

    (The shape of a cell is :class:`fusiond.learn.config.ModelConfig`.)
    """

    dir: str | None = None


@dataclass(frozen=True)
class CoreConfig:
    """Which core runs behind the shell.

    Attributes
    ----------
    kind : str
        ``"fusion"`` (the estimator, default) or ``"hold"``: the benchmark floor, which
        publishes the newest stereo position and DMP orientation per IMU datagram and
        needs no model (:mod:`fusiond.core.floor`; ``bench/daemon.py`` runs it beside the
        real core).
    slow_tick_us : int
        Testing only: busy-wait this long per IMU tick on top of the core's own work, us
        (overload tests and benchmarks); 0 in service.
    """

    kind: str = field(default="fusion", metadata=check(_core_kind))
    slow_tick_us: int = field(default=0, metadata=check(_non_negative))


@dataclass(frozen=True)
class RecordConfig:
    """``path``: an MCAP file that receives every ingested datagram and published pose (None: off)."""

    path: str | None = None


def _view_listen(value: str | None) -> str | None:
    """``[HOST:]PORT`` of the Foxglove live view (HOST default 127.0.0.1), or None (off)."""
    if value is None or value == "":
        return None
    text = value if ":" in value else f"127.0.0.1:{value}"
    parse_hostport(text)
    return text


def _view_hz(value: float) -> float:
    if not 1.0 <= value <= 100.0:
        raise ValueError(f"must be within 1-100 Hz, got {value:g}")
    return value


def _view_fixes(value: str) -> str:
    if value not in ("newest", "all"):
        raise ValueError(f"must be 'newest' or 'all', got {value!r}")
    return value


@dataclass(frozen=True)
class FoxgloveConfig:
    """The Foxglove live view (``fusiond run --foxglove [HOST:]PORT``; off by default).

    Attributes
    ----------
    listen : str or None
        ``HOST:PORT`` of its WebSocket server (Foxglove's protocol; ``PORT`` alone: 127.0.0.1), None: off.
    view_hz : float
        Rate the daemon forwards to the view's process, Hz: each stylus's newest fused pose (and so its
        sigma record) per view tick (decimated from the tick rate); the scene at ``min(view_hz, 10)`` Hz.
    fixes : str
        ``"newest"``: per view tick, each stylus's newest stereo fix and newest DMP orientation (a fix
        stream slower than ``view_hz`` keeps every fix); ``"all"``: every fix as it arrived (each is one
        message, and a message is what the view's CPU goes into).
    cameras_mm : tuple of (x, y, z)
        Camera positions in the fusion frame, mm, shown in the scene.
    registration : str or None
        A stereo calibration JSON with ``rig_to_enu`` (``fusiond stereo``): the cameras' positions
        are taken from it (beside ``cameras_mm``).
    """

    listen: str | None = field(default=None, metadata=check(_view_listen))
    view_hz: float = field(default=20.0, metadata=check(_view_hz))
    fixes: str = field(default="newest", metadata=check(_view_fixes))
    cameras_mm: tuple[tuple[float, ...], ...] = ()
    registration: str | None = None


@dataclass(frozen=True)
class LogConfig:
    """``level``: one of debug, info, warning, error, critical."""

    level: str = field(default="info", metadata=check(_log_level))


@dataclass(frozen=True)
class DaemonConfig:
    """Everything ``fusiond run`` needs, one frozen tree.

    ``fusion``, ``clock`` and ``limits`` hold validated ``(key, value)`` pairs for the core's
    ``FusionConfig`` and ``ClockConfig`` and for :class:`fusiond.protocol.limits.Limits`; build them with
    :meth:`fusion_config`, :meth:`clock_config` and :meth:`limits_config`.
    """

    ingest: IngestConfig = IngestConfig()
    publish: PublishConfig = PublishConfig()
    status: StatusConfig = StatusConfig()
    model: ModelDirConfig = ModelDirConfig()
    core: CoreConfig = CoreConfig()
    record: RecordConfig = RecordConfig()
    foxglove: FoxgloveConfig = FoxgloveConfig()
    log: LogConfig = LogConfig()
    fusion: tuple[tuple[str, Any], ...] = ()
    clock: tuple[tuple[str, Any], ...] = ()
    limits: tuple[tuple[str, Any], ...] = ()
    source: str = "defaults"

    def fusion_config(self):
        """The core's ``FusionConfig`` with this file's overrides."""
        from fusiond.core.fusion import FusionConfig

        return FusionConfig(**dict(self.fusion))

    def clock_config(self):
        """The core's clock alignment settings (:class:`fusiond.core.clock.ClockConfig`) with this file's overrides."""
        from fusiond.core.clock import ClockConfig

        return ClockConfig(**dict(self.clock))

    def limits_config(self):
        """:class:`fusiond.protocol.limits.Limits` with this file's overrides."""
        from fusiond.protocol.limits import Limits

        return Limits(**dict(self.limits))

    def status_socket_path(self, env: typing.Mapping[str, str] | None = None) -> str:
        """The status socket path: the configured one, else ``$RUNTIME_DIRECTORY/status.sock``, else ``/run/fusiond/status.sock``."""
        if self.status.socket:
            return self.status.socket
        return default_status_socket(os.environ if env is None else env)

    def model_dir(self) -> str:
        """The model directory: the configured one, else the repository's ``models/``."""
        return self.model.dir or str(default_model_dir())


def default_status_socket(env: typing.Mapping[str, str]) -> str:
    """``$RUNTIME_DIRECTORY/status.sock`` (first entry when systemd lists several), else ``/run/fusiond/status.sock``."""
    rd = env.get("RUNTIME_DIRECTORY", "")
    if rd:
        return os.path.join(rd.split(":")[0], "status.sock")
    return "/run/fusiond/status.sock"


def default_model_dir() -> Path:
    """The shipped models' directory (one definition: :func:`fusiond.core.cells.default_model_dir`)."""
    from fusiond.core.cells import default_model_dir as shipped  # lazy: onnxruntime only when needed

    return shipped()
