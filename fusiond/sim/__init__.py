"""Sensor simulator: stylus motion, raw MPU-6050, DMP, stereo cameras, controller clocks.

Public API (the agreed interface)::

    from fusiond.sim import SimConfig, simulate, iter_datagrams, SimDatagram, SimSession

``simulate(seed, duration_s, styluses=1, config=SimConfig(), t0_us=...)`` returns a
:class:`SimSession`; :func:`iter_datagrams` streams the same datagrams in arrival
order, endlessly when ``duration_s`` is None.  ``family_config(name)`` gives the
configuration of a motion family (``FAMILIES``: general, palpation, reach, tilt);
``lab_timing(config)`` fixes the stereo latency (35 ms) and occlusion rate (3 a minute) of the
README's headline figures, which ``fusiond simulate`` and the demo use by default.
``docs/SIMULATOR.md`` describes the models and every parameter.
"""

from fusiond.sim.config import (
    FAMILIES,
    ConfigError,
    ControllerClockConfig,
    DmpConfig,
    ImuConfig,
    MotionConfig,
    NetworkConfig,
    Range,
    SimConfig,
    StereoConfig,
    Workspace,
    family_config,
    lab_timing,
    timing_summary,
)
from fusiond.sim.session import (
    DEFAULT_T0_US,
    STREAMS,
    SimDatagram,
    SimSession,
    encode_truth,
    iter_datagrams,
    simulate,
)

__all__ = [
    "FAMILIES", "family_config", "lab_timing", "timing_summary",
    "ControllerClockConfig", "ConfigError", "DmpConfig", "ImuConfig", "MotionConfig", "NetworkConfig", "Range",
    "SimConfig", "StereoConfig", "Workspace", "DEFAULT_T0_US", "STREAMS", "SimDatagram", "SimSession",
    "encode_truth", "iter_datagrams", "simulate",
]
