"""Shared fixtures of the firmware tests: the host C++ compiler (skipped locally, failed in CI when missing)."""

import pytest

from helpers.compiler import require_gxx


@pytest.fixture(scope="session")
def gxx() -> str:
    return require_gxx()
