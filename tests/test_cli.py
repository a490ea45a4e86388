"""The ``fusiond`` command line: sub-command help shows the options' defaults."""

import pytest

from fusiond.cli import main


def _help(argv) -> str:
    with pytest.raises(SystemExit) as e:
        main([*argv, "--help"])
    assert e.value.code == 0


def test_subcommand_help_appends_real_defaults_but_not_for_flags_or_unset_options(capsys):
    _help(["summarize"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--list-gaps N list up to N time gaps per stream in the table (default: 0)" in text
    assert "(default: False)" not in text and "(default: None)" not in text
    assert "(default 3) (default" not in text  # a help that states its default is left as written


def test_top_level_help_lists_check_config(capsys):
    _help([])
    assert "check-config" in capsys.readouterr().out


def test_a_reader_that_goes_away_stops_a_command_quietly(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    sample = Path(__file__).resolve().parents[1] / "tools" / "replay" / "sample.mcap"
    r, w = os.pipe()
    os.close(r)  # `| head` that has already exited
    proc = subprocess.run([sys.executable, "-m", "fusiond", "summarize", str(sample), "--list-gaps", "100"],
                          stdout=w, stderr=subprocess.PIPE, text=True, timeout=120)
    os.close(w)
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.returncode == 141
