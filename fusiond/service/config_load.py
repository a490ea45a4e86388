"""Reading the daemon's configuration: its TOML file, strictly validated, into the tree, and the flags over it.

The file is optional (``/etc/fusiond/fusiond.toml`` when present, or ``--config``); every key has a default,
and command-line flags win over the file.  Validation is strict: an unknown key, a value of the wrong type or a
bad value raises :class:`~fusiond.validate.ConfigError`, which names the file, the dotted key and the reason;
``fusiond run`` prints it and exits with status 2.  The tree itself (:class:`~fusiond.service.config.DaemonConfig`,
its sections, their defaults and each field's value check) is :mod:`fusiond.service.config`.

The ``[fusion]``, ``[clock]`` and ``[limits]`` tables are passed through to the core's ``FusionConfig`` and
``ClockConfig`` (:mod:`fusiond.core.clock`, the alignment of the controllers' clocks) and to
:class:`fusiond.protocol.limits.Limits`: their keys are checked against those dataclasses' fields and their
values by the dataclasses' own checks (:mod:`fusiond.validate`), so the daemon's file follows the core without
this module repeating its parameters.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import tomllib
import types
import typing
from typing import Any

from fusiond.service.config import (
    DEFAULT_PUBLISH,
    DaemonConfig,
    StaticDestination,
    _core_kind,
    _hostport,
    _log_level,
    _view_listen,
)
from fusiond.validate import ConfigError, parse_hostport

DEFAULT_CONFIG_PATH = "/etc/fusiond/fusiond.toml"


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
