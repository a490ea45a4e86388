"""The floors of docs/DEVELOPING.md hold: `lint-imports` keeps every contract of pyproject.toml, and breaks them
when a module imports upwards or the core reads a clock (so a broken floor fails `make test`)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _lint_imports(root: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` over the packages under ``root`` with ``root/pyproject.toml``'s contracts."""
    code = "import sys; from importlinter.cli import lint_imports_command; sys.exit(lint_imports_command())"
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([sys.executable, "-c", code, "--no-cache", "--config", str(root / "pyproject.toml")],
                          cwd=root, env=env, capture_output=True, text=True, timeout=120)


def test_every_floor_contract_is_kept():
    res = _lint_imports(REPO)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 broken" in res.stdout


def _copy_packages(dst: Path) -> None:
    for pkg in ("fusiond", "stereo"):
        shutil.copytree(REPO / pkg, dst / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.so", "*.c"))
    shutil.copy(REPO / "pyproject.toml", dst / "pyproject.toml")


def test_a_clock_read_in_the_core_and_an_upward_import_break_the_contracts(tmp_path):
    _copy_packages(tmp_path)
    with open(tmp_path / "fusiond" / "core" / "poses.py", "a") as fh:
        fh.write("\nimport time  # noqa: E402\n")
    with open(tmp_path / "fusiond" / "recording" / "__init__.py", "a") as fh:
        fh.write("\nfrom fusiond.service import config  # noqa: E402\n")
    res = _lint_imports(tmp_path)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "fusiond.core is pure: no asyncio, sockets, torch or clock BROKEN" in res.stdout
    assert "fusiond.core.poses -> time" in res.stdout
    assert "fusiond.recording is not allowed to import fusiond.service" in res.stdout


def test_docs_developing_names_every_module_on_a_floor():
    """Every top-level module and package of fusiond/ sits on a floor of docs/DEVELOPING.md, and every module of
    the pure core has its line in the core's table."""
    doc = (REPO / "docs" / "DEVELOPING.md").read_text()
    top = sorted(p.name + ("/" if p.is_dir() else "") for p in (REPO / "fusiond").iterdir()
                 if (p.suffix == ".py" and p.name != "__init__.py") or (p / "__init__.py").exists())
    missing = [name for name in top if f"fusiond/{name}" not in doc]
    assert not missing, f"not on a floor in docs/DEVELOPING.md: {missing}"
    core = sorted(p.name for p in (REPO / "fusiond" / "core").glob("*.py") if p.name != "__init__.py")
    missing = [name for name in core if f"| `{name}` |" not in doc]
    assert not missing, f"no line in docs/DEVELOPING.md's core table: {missing}"
