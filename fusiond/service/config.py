"""Daemon configuration: a frozen dataclass tree, read from TOML, overridden by flags.

The file is optional (``/etc/fusiond/fusiond.toml`` when present, or ``--config``);
every key has a default, and command-line flags win over the file.  Validation is
strict: an unknown key, a value of the wrong type or a bad value raises
:class:`ConfigError`, which names the file, the dotted key and the reason; ``fusiond
run`` prints it and exits with status 2.

The ``[fusion]``, ``[clock]`` and ``[limits]`` tables are passed through to the core's
``FusionConfig`` and ``ClockConfig`` (:mod:`fusiond.core.clock`, the alignment of the
controllers' clocks) and to :class:`fusiond.protocol.limits.Limits`: their keys are checked
against those dataclasses' fields and their values by the dataclasses' own checks
(:mod:`fusiond.validate`), so the daemon's file follows the core without this module
repeating its parameters.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fusiond.validate import ConfigError, check, parse_hostport  # noqa: F401  (ConfigError, parse_hostport: this module's names too)

DEFAULT_CONFIG_PATH = "/etc/fusiond/fusiond.toml"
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
        ``drain_max`` datagrams) is taken, and a stylus whose oldest waiting IMU sample
        arrived (kernel receive time) more than this long ago has its waiting samples merged
        into one tick (:mod:`fusiond.core.overload`; the pose carries ``ov``), instead of
        queued into poses that grow ever older.  The age of a pose under overload stays
        near twice this.  0 turns it off.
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
        Rate the view hands messages to the Foxglove SDK, Hz: each stylus's newest fused pose and its sigma
        record per view tick (decimated from the tick rate); the scene at ``min(view_hz, 10)`` Hz.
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


# ----------------------------------------------------------------------------
# TOML -> tree

_TYPE_WORDS = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}


def _describe(tp) -> str:
    if tp in _TYPE_WORDS:
        return _TYPE_WORDS[tp]
    if dataclasses.is_dataclass(tp):
        return "a table"
    if typing.get_origin(tp) is tuple:
        return "an array"
    return str(tp)


def _strip_optional(tp):
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return tp


def _convert(tp, value, key: str, source: str):
    """Check ``value`` (from TOML) against the annotation ``tp``; return the converted value."""
    tp = _strip_optional(tp)
    if dataclasses.is_dataclass(tp):
        if tp is StaticDestination and isinstance(value, str):
            value = {"address": value}
        if not isinstance(value, dict):
            raise ConfigError(source, key, f"must be {_describe(tp)}, got {type(value).__name__}")
        return _build(tp, value, key, source)
    if typing.get_origin(tp) is tuple:
        if not isinstance(value, list):
            raise ConfigError(source, key, f"must be an array, got {type(value).__name__}")
        args = typing.get_args(tp)
        item_tp = args[0] if args else Any
        return tuple(_convert(item_tp, v, f"{key}[{i}]", source) for i, v in enumerate(value))
    if tp is Any:
        return value
    if tp is float:
        if type(value) not in (int, float):
            raise ConfigError(source, key, f"must be a number, got {type(value).__name__} {value!r}")
        return float(value)
    if tp in (int, str, bool):
        if type(value) is not tp:
            raise ConfigError(source, key, f"must be {_describe(tp)}, got {type(value).__name__} {value!r}")
        return value
    return value  # an annotation we do not check here: the target's constructor does


def _build(cls, table: dict, prefix: str, source: str):
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "source"}
    kwargs = {}
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else k
        f = fields.get(k)
        if f is None:
            raise ConfigError(source, key, f"unknown key (expected one of: {', '.join(fields)})")
        if k in _PASSTHROUGH and cls is DaemonConfig:
            kwargs[k] = _passthrough(k, v, source)
            continue
        value = _convert(hints[k], v, key, source)
        check = f.metadata.get("check")
        if check is not None:
            try:
                value = check(value)
            except ValueError as exc:
                raise ConfigError(source, key, str(exc)) from None
        kwargs[k] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(source, prefix or "(top level)", str(exc)) from None


_PASSTHROUGH = {  # table -> (module, dataclass) it is passed to, imported when a file has the table
    "fusion": ("fusiond.core.fusion", "FusionConfig"),
    "clock": ("fusiond.core.clock", "ClockConfig"),
    "limits": ("fusiond.protocol.limits", "Limits"),
}


def _passthrough(name: str, table, source: str) -> tuple[tuple[str, Any], ...]:
    """Validate ``[fusion]`` / ``[clock]`` / ``[limits]`` against the target dataclass; return sorted pairs."""
    import importlib

    if not isinstance(table, dict):
        raise ConfigError(source, name, f"must be a table, got {type(table).__name__}")
    module, cls_name = _PASSTHROUGH[name]
    try:
        target = getattr(importlib.import_module(module), cls_name)
    except ImportError as exc:
        raise ConfigError(source, name, f"the fusion core is not available ({exc})") from None
    hints = typing.get_type_hints(target)
    names = [f.name for f in dataclasses.fields(target)]
    pairs = []
    for k, v in table.items():
        key = f"{name}.{k}"
        if k not in names:
            raise ConfigError(source, key, f"unknown key (expected one of: {', '.join(names)})")
        value = _convert(hints.get(k, Any), v, key, source)
        if isinstance(value, list):
            value = tuple(value)
        pairs.append((k, value))
    pairs.sort()
    try:
        target(**dict(pairs))
    except (TypeError, ValueError) as exc:
        raise ConfigError(source, name, str(exc)) from None
    return tuple(pairs)


_WILDCARDS = {"0.0.0.0": 4, "": 4, "::": 6}


def _ip_version(host: str) -> int | None:
    try:
        return ipaddress.ip_address(host).version
    except ValueError:
        return None  # a host name: compared as written (no name lookup at validation)


def listen_clash(ingest: str, publish: str) -> str | None:
    """Why the ingest and publish sockets cannot both bind, or None when they can.

    Two UDP sockets clash on the same port (other than 0, an ephemeral one) when their hosts
    are equal, or when one is a wildcard that covers the other: ``0.0.0.0`` covers every
    IPv4 address, ``::`` every address (Linux binds ``::`` dual-stack by default).

    Parameters
    ----------
    ingest, publish : str
        ``HOST:PORT`` of each socket (already checked by :func:`parse_hostport`).

    Returns
    -------
    str or None
        The reason, naming both addresses.
    """
    (h1, p1), (h2, p2) = parse_hostport(ingest), parse_hostport(publish)
    if p1 != p2 or p1 == 0:
        return None
    same = h1 == h2
    for wild, other in ((h1, h2), (h2, h1)):
        fam = _WILDCARDS.get(wild)
        if fam == 6 or (fam == 4 and _ip_version(other) in (4, None)):
            same = True
    if not same:
        return None
    return (f"the ingest address {ingest} and the publish address {publish} are the same UDP port {p1} "
            f"on the same host: give the publish socket another port (default {DEFAULT_PUBLISH})")


def _check_listen_clash(cfg: DaemonConfig, source: str, key: str) -> None:
    why = listen_clash(cfg.ingest.listen, cfg.publish.listen)
    if why:
        raise ConfigError(source, key, why)


def parse_config(table: dict, source: str = "config") -> DaemonConfig:
    """Build a :class:`DaemonConfig` from a parsed TOML table.

    Parameters
    ----------
    table : dict
        The TOML document (``tomllib.loads``).
    source : str
        Named in errors (the file path).

    Raises
    ------
    ConfigError
        On an unknown key, a wrong type or a bad value.
    """
    cfg = _build(DaemonConfig, table, "", source)
    _check_listen_clash(cfg, source, "publish.listen")
    return dataclasses.replace(cfg, source=source)


def load_config(path: str | os.PathLike | None) -> DaemonConfig:
    """Read a TOML file (or return the defaults when ``path`` is None).

    Raises
    ------
    ConfigError
        When the file cannot be read, is not TOML, or holds a bad value.
    """
    if path is None:
        return DaemonConfig()
    source = str(path)
    try:
        with open(path, "rb") as fh:
            table = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(source, "(file)", "no such file") from None
    except OSError as exc:
        raise ConfigError(source, "(file)", f"cannot read it: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "(file)", f"not valid TOML: {exc}") from None
    return parse_config(table, source)


def resolve_config_path(flag: str | None) -> str | None:
    """The config file to read: ``--config`` when given, else the system file when present."""
    if flag:
        return flag
    return DEFAULT_CONFIG_PATH if os.path.exists(DEFAULT_CONFIG_PATH) else None


def apply_overrides(cfg: DaemonConfig, *, ingest: str | None = None, publish: str | None = None,
                    status_socket: str | None = None, model: str | None = None, record: str | None = None,
                    log_level: str | None = None, core: str | None = None,
                    foxglove: str | None = None) -> DaemonConfig:
    """Return ``cfg`` with the command-line flags that were given (not None) applied.

    Raises
    ------
    ConfigError
        Naming the flag, when a flag's value is bad.
    """
    src = "command line"
    r = dataclasses.replace
    try:
        if ingest is not None:
            cfg = r(cfg, ingest=r(cfg.ingest, listen=_hostport(ingest)))
    except ValueError as exc:
        raise ConfigError(src, "--ingest", str(exc)) from None
    try:
        if publish is not None:
            cfg = r(cfg, publish=r(cfg.publish, listen=_hostport(publish)))
    except ValueError as exc:
        raise ConfigError(src, "--publish", str(exc)) from None
    if status_socket is not None:
        if not status_socket:
            raise ConfigError(src, "--status-socket", "must be a path")
        cfg = r(cfg, status=r(cfg.status, socket=status_socket))
    if model is not None:
        cfg = r(cfg, model=r(cfg.model, dir=model))
    try:
        if core is not None:
            cfg = r(cfg, core=r(cfg.core, kind=_core_kind(core)))
    except ValueError as exc:
        raise ConfigError(src, "--core", str(exc)) from None
    if record is not None:
        if not record.endswith(".mcap"):
            raise ConfigError(src, "--record", f"must name an .mcap file, got {record!r}")
        cfg = r(cfg, record=r(cfg.record, path=record))
    try:
        if log_level is not None:
            cfg = r(cfg, log=r(cfg.log, level=_log_level(log_level)))
    except ValueError as exc:
        raise ConfigError(src, "--log-level", str(exc)) from None
    try:
        if foxglove is not None:
            cfg = r(cfg, foxglove=r(cfg.foxglove, listen=_view_listen(foxglove)))
    except ValueError as exc:
        raise ConfigError(src, "--foxglove", str(exc)) from None
    if ingest is not None or publish is not None:
        _check_listen_clash(cfg, src, "--publish" if publish is not None else "--ingest")
    return cfg
