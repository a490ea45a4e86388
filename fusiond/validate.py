"""One way to check a configuration: the error, the field checks, the conditions, the address parsers.

Every frozen configuration dataclass of fusiond (the core's ``FusionConfig`` and ``ClockConfig``, the
simulator's ``SimConfig``, the learning configs, the daemon's TOML tree) reports a value it cannot use the same
way: a :class:`ConfigError` that names the key and the reason (and, for a file, the file).

- A check that concerns one field is written beside the field, as ``field(default=..., metadata=check(fn))``:
  ``fn(value)`` returns the value (the daemon's TOML builder takes what it returns: a check may normalise) or
  raises ``ValueError(reason)``.  :func:`check_fields` (from a dataclass's ``__post_init__``) runs them all;
  :func:`number`, :func:`integer`, :data:`boolean` and :func:`one_of` build the common ones.
- A condition over several fields (or nested ones) is :func:`require`.

On the lowest floor (it imports nothing of fusiond), so every floor can use it.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Any, Callable

__all__ = ["ConfigError", "check", "check_fields", "require", "number", "integer", "boolean", "one_of",
           "finite_vector", "parse_hostport", "hostport_arg"]


class ConfigError(ValueError):
    """A configuration value that cannot be used.

    Parameters
    ----------
    source : str or None
        Where the value came from: the file (or ``"command line"``); None for a dataclass built in code, whose
        ``key`` then names the class (``FusionConfig.history_s``).
    key : str
        Dotted key (``publish.max_subscribers``, ``SimConfig.imu.dlpf_cfg``) or flag (``--ingest``).
    reason : str
        What is wrong with it, in words a user can act on.

    The message is ``"{source}: {key}: {reason}"``, or ``"{key}: {reason}"`` without a source.
    """

    def __init__(self, source: str | None, key: str, reason: str) -> None:
        super().__init__(f"{source}: {key}: {reason}" if source else f"{key}: {reason}")
        self.source = source
        self.key = key
        self.reason = reason


def check(fn: Callable[[Any], Any]) -> dict:
    """Field metadata holding the field's check: ``field(default=..., metadata=check(fn))``."""
    return {"check": fn}


def check_fields(obj: Any, owner: str | None = None) -> None:
    """Run the check of every field of the dataclass instance ``obj`` that has one (:func:`check`).

    Raises
    ------
    ConfigError
        For the first field whose check fails: key ``{owner}.{field}`` (owner default: the class name), reason
        the check's with the value: ``"must be a number > 0 (got -1)"``.
    """
    owner = type(obj).__name__ if owner is None else owner
    for f in dataclasses.fields(obj):
        fn = f.metadata.get("check")
        if fn is None:
            continue
        value = getattr(obj, f.name)
        try:
            fn(value)
        except ValueError as exc:
            raise ConfigError(None, f"{owner}.{f.name}", f"{exc} (got {value!r})") from None


def require(ok: bool, key: str, reason: str, *, owner: str | None = None, source: str | None = None) -> None:
    """Raise :class:`ConfigError` (``source``, ``{owner}.{key}`` or ``key``, ``reason``) unless ``ok``."""
    if not ok:
        raise ConfigError(source, f"{owner}.{key}" if owner else key, reason)


# ----------------------------------------------------------------------------
# the common checks (each returns the value or raises ValueError(reason))


def _is_number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float))


def number(*, gt: float | None = None, ge: float | None = None, le: float | None = None,
           unit: str = "") -> Callable[[Any], Any]:
    """A check: an int or float (not a bool) with the bounds given.

    The reason reads ``must be a number > 0``, ``must be a number >= 0`` (one bound) or ``must be a number in
    (0, 50] mm`` (a lower and an upper one; ``unit`` appended).
    """
    if le is None:
        lo_text = f"> {gt:g}" if gt is not None else f">= {ge:g}"
    else:
        lo_text = f"in ({gt:g}, {le:g}]" if gt is not None else f"in [{ge:g}, {le:g}]"
    reason = f"must be a number {lo_text}" + (f" {unit}" if unit else "")

    def fn(v):
        if not _is_number(v) or (gt is not None and not v > gt) or (ge is not None and not v >= ge) \
                or (le is not None and not v <= le):
            raise ValueError(reason)
        return v

    return fn


def integer(ge: int) -> Callable[[Any], Any]:
    """A check: an int (not a bool) ``>= ge``; the reason reads ``must be an integer >= 1``."""
    def fn(v):
        if isinstance(v, bool) or not isinstance(v, int) or v < ge:
            raise ValueError(f"must be an integer >= {ge}")
        return v

    return fn


def boolean(v: Any) -> bool:
    """A check: ``True`` or ``False``; the reason reads ``must be true or false``."""
    if not isinstance(v, bool):
        raise ValueError("must be true or false")
    return v


def one_of(choices: tuple) -> Callable[[Any], Any]:
    """A check: one of ``choices``; the reason lists them (``must be one of filter, cascade``)."""
    reason = f"must be one of {', '.join(map(str, choices))}"

    def fn(v):
        if v not in choices:
            raise ValueError(reason)
        return v

    return fn


_COUNT_WORDS = {2: "two", 3: "three", 4: "four"}


def finite_vector(n: int, bound: float, unit: str) -> Callable[[Any], Any]:
    """A check: a tuple or list of ``n`` finite numbers, each within ``+-bound``."""
    reason = f"must be {_COUNT_WORDS.get(n, n)} numbers, {unit}, each within +-{bound:g}"

    def fn(v):
        if not isinstance(v, (tuple, list)) or len(v) != n or any(
                not _is_number(x) or not math.isfinite(x) or abs(x) > bound for x in v):
            raise ValueError(reason)
        return v

    return fn


# ----------------------------------------------------------------------------
# network addresses


def parse_hostport(text: str) -> tuple[str, int]:
    """Split ``HOST:PORT`` (``[v6]:PORT`` for IPv6) into ``(host, port)``.

    Parameters
    ----------
    text : str
        ``"0.0.0.0:47800"``, ``"localhost:47810"``, ``"[::1]:47800"``.

    Returns
    -------
    tuple of (str, int)
        Host (without brackets) and port in 0..65535.

    Raises
    ------
    ValueError
        When the text is not of that form.
    """
    if not isinstance(text, str) or not text:
        raise ValueError("expected 'HOST:PORT'")
    if text.startswith("["):
        host, sep, port = text[1:].partition("]:")
        if not sep:
            raise ValueError(f"expected '[IPv6]:PORT', got {text!r}")
    else:
        host, sep, port = text.rpartition(":")
        if not sep or ":" in host:
            raise ValueError(f"expected 'HOST:PORT' (IPv6 as '[addr]:PORT'), got {text!r}")
    if not host:
        raise ValueError(f"missing host in {text!r}")
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"port must be an integer in 0..65535, got {port!r}")
    return host, int(port)


def hostport_arg(text: str) -> tuple[str, int]:
    """An argparse ``type``: ``HOST:PORT`` (port 1..65535) as ``(host, port)``; an empty host is 127.0.0.1.

    Used by the senders' ``--to`` (``fusiond serial-bridge``, ``fusiond stereo send``).

    Raises
    ------
    argparse.ArgumentTypeError
        ``expected HOST:PORT, got '...'``.
    """
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host or "127.0.0.1", int(port)
