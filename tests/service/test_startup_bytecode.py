"""The daemon says at start-up when its modules ran without a bytecode cache (a slow start every time)."""

from __future__ import annotations

import importlib.util

from fusiond.service import lifecycle


def test_modules_without_a_bytecode_cache_are_named(monkeypatch, tmp_path):
    monkeypatch.setattr(importlib.util, "cache_from_source", lambda src: str(tmp_path / "missing.pyc"))
    uncached = lifecycle._modules_without_bytecode()
    assert "fusiond.service.lifecycle" in uncached
    assert all(name.partition(".")[0] in ("fusiond", "stereo") for name in uncached)


def test_a_cache_newer_than_its_source_counts_as_compiled(monkeypatch):
    monkeypatch.setattr(importlib.util, "cache_from_source", lambda src: src)  # same mtime as the source
    assert lifecycle._modules_without_bytecode() == []
