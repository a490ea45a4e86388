"""The firmware tests' compiler gate: skip locally, fail in CI."""

import pytest

from helpers import compiler as gate


@pytest.mark.parametrize("ci", ["1", "true", "yes"])
def test_missing_gxx_fails_the_firmware_tests_in_ci(monkeypatch, ci):
    monkeypatch.setenv("CI", ci)
    monkeypatch.setattr(gate.shutil, "which", lambda name: None)
    with pytest.raises(pytest.fail.Exception, match="CI must have one"):
        gate.require_gxx()


@pytest.mark.parametrize("ci", [None, "", "0", "false"])
def test_missing_gxx_skips_them_outside_ci(monkeypatch, ci):
    if ci is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", ci)
    monkeypatch.setattr(gate.shutil, "which", lambda name: None)
    with pytest.raises(pytest.skip.Exception, match="g\\+\\+ not found"):
        gate.require_gxx()
