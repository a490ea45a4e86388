"""The compiled modules (``setup.py`` builds them) and whether this process runs each one.

Each module is optional. Without a C compiler at install, or with ``FUSIOND_PURE_PYTHON=1``, its Python
reference runs instead: the same results, more CPU. At start-up the daemon names the modules it is not running
in one warning (:func:`not_running`); ``fusiond status --json`` lists them under ``model.not_compiled``.
"""

from __future__ import annotations

import sys

__all__ = ["modules", "not_running"]

# (source, what it compiles, the Python module that uses it, the attribute that is None when it is not used)
_MODULES = (
    ("fusiond/core/_ekf.c", "the filter's hot loops", "fusiond.core.estimator", "_ekf"),
    ("fusiond/core/_envelope.c", "the clock aligner's envelope refit", "fusiond.core.clock", "_envelope_c"),
    ("fusiond/core/_clock.c", "the clock aligner", "fusiond.core.clock", "_clock"),
    ("fusiond/core/_dmplag.c", "the DMP lag estimate's comparison", "fusiond.core.dmplag", "_compare_c"),
    ("fusiond/protocol/_codec.c", "the codec's per-tick cases", "fusiond.protocol.codec", "_fast_imu"),
    ("fusiond/service/_udp.c", "the ingest socket's batched read", "fusiond.service.net", "_udp"),
)


def modules() -> list[tuple[str, str, bool]]:
    """``(source, what it compiles, running)`` for the compiled modules of the Python modules this process loaded.

    A module whose user is not imported (the benchmark floor has no estimator) is left out: it costs nothing.
    """
    out = []
    for src, what, user, attr in _MODULES:
        mod = sys.modules.get(user)
        if mod is not None:
            out.append((src, what, getattr(mod, attr, None) is not None))
    return out


def not_running() -> list[str]:
    """The compiled modules whose Python reference this process runs instead, as ``"source (what)"``."""
    return [f"{src} ({what})" for src, what, running in modules() if not running]
