"""The host C++ compiler for the tests that build C++ (tests/firmware/).

Locally a missing g++ skips these tests (with the reason); in CI (``CI`` set to anything but
``""``, ``0`` or ``false``, as CI services and ``.ci/run`` do) it fails them, so a CI image without a
compiler cannot pass the firmware checks by skipping them.
"""

import os
import shutil

import pytest


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def require_gxx() -> str:
    """The host g++; skips the test when it is missing, or fails it in CI."""
    path = shutil.which("g++")
    if path is None:
        msg = "g++ not found: the firmware tests need a host C++ compiler (apt-get install g++)"
        if in_ci():
            pytest.fail(msg + "; CI must have one", pytrace=False)
        pytest.skip(msg)
    return path
