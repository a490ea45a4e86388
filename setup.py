"""Build of the compiled modules: ``fusiond.core._ekf`` (the estimator's hot loops),
``fusiond.core._envelope`` (the clock aligner's envelope fit), ``fusiond.core._clock`` (the clock
aligner), ``fusiond.core._dmplag`` (the DMP lag estimate's comparison), ``fusiond.protocol._codec``
(the codec's per-tick cases) and ``fusiond.service._udp`` (the ingest socket's batched read).

Everything else is in pyproject.toml.  The extensions are optional: without a C
compiler the install still succeeds and the estimator runs its pure-Python
reference path (slower; ``fusiond status`` and the daemon's start-up log say so).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("fusiond.core._ekf", ["fusiond/core/_ekf.c"], optional=True,
                             extra_compile_args=["-O2", "-std=c99", "-Wall", "-Wextra"]),
                   # bit-identical to the Python it replaces: no fused multiply-add (fusiond/core/_envelope.c)
                   Extension("fusiond.core._envelope", ["fusiond/core/_envelope.c"], optional=True,
                             extra_compile_args=["-O2", "-std=gnu11", "-Wall", "-Wextra", "-ffp-contract=off"]),
                   # the online clock aligner, bit-identical to fusiond/core/clock.py's (no fused multiply-add)
                   Extension("fusiond.core._clock", ["fusiond/core/_clock.c"], optional=True,
                             extra_compile_args=["-O2", "-std=gnu11", "-Wall", "-Wextra", "-ffp-contract=off"]),
                   # the DMP lag estimate's comparison step, bit-identical to fusiond/core/dmplag.py's numpy
                   Extension("fusiond.core._dmplag", ["fusiond/core/_dmplag.c"], optional=True,
                             extra_compile_args=["-O2", "-std=gnu11", "-Wall", "-Wextra", "-ffp-contract=off"]),
                   # the codec's per-tick cases (an imu decode, a pose encode): fast paths over the Python's
                   Extension("fusiond.protocol._codec", ["fusiond/protocol/_codec.c"], optional=True,
                             extra_compile_args=["-O2", "-std=gnu11", "-Wall", "-Wextra"]),
                   # the ingest socket read with recvmmsg (Linux): the daemon's shell, not its core
                   Extension("fusiond.service._udp", ["fusiond/service/_udp.c"], optional=True,
                             extra_compile_args=["-O2", "-std=gnu11", "-Wall", "-Wextra"])])
