"""``fusiond check-config FILE``: the loader of ``fusiond run`` without starting the daemon."""

from pathlib import Path

from fusiond.cli import main as cli

REPO = Path(__file__).resolve().parents[2]


def test_check_config_on_a_good_file_prints_one_summary_line_and_exits_0(tmp_path, capsys):
    p = tmp_path / "good.toml"
    p.write_text('[ingest]\nlisten = "127.0.0.1:47800"\n[publish]\nlisten = "127.0.0.1:47810"\n'
                 'static = ["127.0.0.1:47900"]\n')
    assert cli(["check-config", str(p)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 1
    assert out[0].startswith(f"{p}: ok") and "ingest 127.0.0.1:47800" in out[0] and "1 static destination" in out[0]


def test_check_config_accepts_the_shipped_sample(capsys):
    assert cli(["check-config", str(REPO / "deploy" / "fusiond.toml")]) == 0
    assert "0 static destinations" in capsys.readouterr().out


def test_check_config_on_a_bad_file_exits_2_with_the_message_run_prints(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text("[publish]\nmax_subscribers = 0\n")
    assert cli(["check-config", str(p)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert f"bad configuration: {p}: publish.max_subscribers: must be >= 1" in captured.err


def test_check_config_on_a_missing_file_exits_2_naming_it(tmp_path, capsys):
    assert cli(["check-config", str(tmp_path / "absent.toml")]) == 2
    assert "absent.toml" in capsys.readouterr().err


def test_check_config_checks_the_model_directory_when_run_would_load_cells(tmp_path, capsys):
    p = tmp_path / "cascade.toml"
    p.write_text(f'[fusion]\nestimator = "cascade"\n[model]\ndir = "{tmp_path / "nowhere"}"\n')
    assert cli(["check-config", str(p)]) == 3  # fusiond run's "no model" status
    err = capsys.readouterr().err
    assert f"model directory {tmp_path / 'nowhere'} does not exist" in err


def test_filter_engine_warns_that_a_missing_model_directory_is_not_used(tmp_path, caplog):
    from fusiond.service.config_load import parse_config
    from fusiond.service.engine import load_engine

    cfg = parse_config({"model": {"dir": str(tmp_path / "nowhere")}}, "f.toml")
    _, model = load_engine(cfg)  # the default engine loads no cells: a warning, not an error
    assert model["name"] == "filter"
    assert f"model directory {tmp_path / 'nowhere'} does not exist" in caplog.text
