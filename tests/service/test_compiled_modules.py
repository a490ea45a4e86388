"""The one list of compiled modules (fusiond.service.compiled): what the start-up warning and the status name."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

_SOURCES = ["fusiond/core/_ekf.c", "fusiond/core/_envelope.c", "fusiond/core/_clock.c", "fusiond/core/_dmplag.c",
            "fusiond/protocol/_codec.c", "fusiond/service/_udp.c"]
_PROBE = ("import fusiond.core.fusion, fusiond.core.estimator, fusiond.service.net, fusiond.protocol.codec\n"
          "from fusiond.service import compiled\n"
          "print('\\n'.join(compiled.not_running()))")


def _not_running(**env) -> list[str]:
    out = subprocess.run([sys.executable, "-c", _PROBE], env=dict(os.environ, **env), capture_output=True, text=True,
                         check=True).stdout
    return [line.split(" (")[0] for line in out.splitlines() if line]


def test_pure_python_mode_names_every_compiled_module_once():
    assert _not_running(FUSIOND_PURE_PYTHON="1") == _SOURCES


def test_a_normal_process_names_only_the_modules_that_are_not_built():
    unbuilt = [s for s in _SOURCES if importlib.util.find_spec(s[:-2].replace("/", ".")) is None]
    env = {k: v for k, v in os.environ.items() if k != "FUSIOND_PURE_PYTHON"}
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True).stdout
    assert [line.split(" (")[0] for line in out.splitlines() if line] == unbuilt


def test_modules_whose_user_is_not_loaded_are_left_out():
    code = ("import fusiond.core.floor\nfrom fusiond.service import compiled\n"
            "print([s for s, _w, _r in compiled.modules()])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "fusiond/core/_ekf.c" not in out and "fusiond/core/_dmplag.c" not in out  # the floor has no estimator
