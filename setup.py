"""Build of the one compiled module, ``fusiond.core._ekf`` (the estimator's hot loops).

Everything else is in pyproject.toml.  The extension is optional: without a C
compiler the install still succeeds and the estimator runs its pure-Python
reference path (slower; ``fusiond status`` and the daemon's start-up log say so).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("fusiond.core._ekf", ["fusiond/core/_ekf.c"], optional=True,
                             extra_compile_args=["-O2", "-std=c99", "-Wall", "-Wextra"])])
