"""Config file + flags: defaults, strict validation, errors naming file/key/reason, exit 2."""

import argparse
from pathlib import Path

import pytest

from fusiond.service import cli
from fusiond.service.config import LOOPBACK_NETS, DaemonConfig, default_status_socket
from fusiond.service.config_load import apply_overrides, load_config, parse_config
from fusiond.validate import ConfigError, parse_hostport

REPO = Path(__file__).resolve().parents[2]


def _write(tmp_path, text: str) -> Path:
    p = tmp_path / "fusiond.toml"
    p.write_text(text)
    return p


def _run_args(**kw) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    argv = []
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", v]
    return p.parse_args(argv)


def test_defaults_listen_on_the_protocol_ports_and_allow_loopback_only():
    cfg = DaemonConfig()
    assert parse_hostport(cfg.ingest.listen) == ("0.0.0.0", 47800)
    assert parse_hostport(cfg.publish.listen) == ("0.0.0.0", 47810)
    assert cfg.ingest.allow.networks("imu") == LOOPBACK_NETS
    assert cfg.publish.clients == LOOPBACK_NETS
    assert not cfg.ingest.allow.configured


def test_status_socket_defaults_to_runtime_directory_then_run():
    assert default_status_socket({"RUNTIME_DIRECTORY": "/run/x"}) == "/run/x/status.sock"
    assert default_status_socket({}) == "/run/fusiond/status.sock"


def test_shipped_sample_config_is_accepted(tmp_path):
    cfg = load_config(REPO / "deploy" / "fusiond.toml")
    assert cfg.ingest.allow.configured
    assert cfg.publish.max_subscribers == 8
    assert cfg.publish.static == ()  # copied verbatim, it sends poses to no one unasked
    assert cfg.source.endswith("fusiond.toml")


def test_shipped_sample_static_destinations_parse_once_uncommented(tmp_path):
    text = (REPO / "deploy" / "fusiond.toml").read_text()
    block = text[text.index("# static = ["):]
    block = block[:block.index("# ]") + 3]
    uncommented = "\n".join(line.removeprefix("# ") for line in block.splitlines())
    cfg = load_config(_write(tmp_path, text.replace(block, uncommented)))
    assert [d.dev for d in cfg.publish.static] == [None, 0]


def test_unknown_key_names_file_and_dotted_key(tmp_path):
    p = _write(tmp_path, "[publish]\nmax_subscriber = 3\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert e.value.source == str(p)
    assert e.value.key == "publish.max_subscriber"
    assert "unknown key" in e.value.reason and "max_subscribers" in e.value.reason


def test_wrong_type_is_refused_with_the_expected_type(tmp_path):
    p = _write(tmp_path, '[publish]\nmax_subscribers = "8"\n')
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert e.value.key == "publish.max_subscribers"
    assert "integer" in e.value.reason


@pytest.mark.parametrize("text,key,words", [
    ('[ingest]\nlisten = "0.0.0.0"\n', "ingest.listen", "HOST:PORT"),
    ('[ingest]\nlisten = "0.0.0.0:99999"\n', "ingest.listen", "port"),
    ('[ingest.allow]\nimu = ["192.168.1.300"]\n', "ingest.allow.imu", "not an IP address"),
    ('[publish]\nmax_subscribers = 0\n', "publish.max_subscribers", ">= 1"),
    ('[publish]\nstatic = [{ address = "h:1", dev = 300 }]\n', "publish.static[0].dev", "0..255"),
    ('[log]\nlevel = "loud"\n', "log.level", "one of"),
    ('[limits]\nquat_norm_tol = "x"\n', "limits.quat_norm_tol", "number"),
    ('[limits]\nno_such = 1\n', "limits.no_such", "unknown key"),
    ('[clock]\nno_such = 1\n', "clock.no_such", "unknown key"),
    ('[clock]\njump_count = 1.5\n', "clock.jump_count", "integer"),
    ('[clock]\nbin_s = -0.1\n', "clock", "ClockConfig.bin_s: must be a number > 0"),
    ('[clock]\nwindow_s = 0.1\n', "clock", "ClockConfig.window_s: must be at least two bins"),
])
def test_bad_values_name_the_key_and_the_reason(tmp_path, text, key, words):
    with pytest.raises(ConfigError) as e:
        load_config(_write(tmp_path, text))
    assert e.value.key == key
    assert words in e.value.reason


def test_not_toml_and_missing_file_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(_write(tmp_path, "[ingest\n"))
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "absent.toml")


def test_flags_override_the_file(tmp_path):
    cfg = parse_config({"ingest": {"listen": "127.0.0.1:1000"}, "log": {"level": "debug"}}, "f.toml")
    cfg = apply_overrides(cfg, ingest="127.0.0.1:2000", record="x.mcap")
    assert cfg.ingest.listen == "127.0.0.1:2000"
    assert cfg.log.level == "debug"  # not given as a flag: the file's value stays
    assert cfg.record.path == "x.mcap"


def test_bad_flag_names_the_flag():
    with pytest.raises(ConfigError) as e:
        apply_overrides(DaemonConfig(), publish="nowhere")
    assert e.value.key == "--publish" and e.value.source == "command line"


def test_run_exits_2_and_prints_file_key_reason_on_bad_config(tmp_path, capsys):
    p = _write(tmp_path, "[ingest]\nrcvbuf_bytes = -1\n")
    assert cli.main(_run_args(config=str(p))) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "ingest.rcvbuf_bytes" in err and ">= 1" in err


def test_ipv6_listen_address_parses_with_brackets():
    assert parse_hostport("[::1]:47800") == ("::1", 47800)
    with pytest.raises(ValueError):
        parse_hostport("::1:47800")


@pytest.mark.parametrize("ingest,publish", [
    ("127.0.0.1:47800", "127.0.0.1:47800"),
    ("0.0.0.0:47800", "127.0.0.1:47800"),   # the wildcard covers the specific address
    ("192.168.50.10:47800", "0.0.0.0:47800"),
    ("[::]:47800", "127.0.0.1:47800"),       # :: binds dual-stack
])
def test_ingest_and_publish_on_the_same_port_are_refused_naming_the_clash(tmp_path, ingest, publish):
    p = _write(tmp_path, f'[ingest]\nlisten = "{ingest}"\n[publish]\nlisten = "{publish}"\n')
    with pytest.raises(ConfigError) as e:
        load_config(p)
    assert e.value.source == str(p) and e.value.key == "publish.listen"
    assert ingest in e.value.reason and publish in e.value.reason and "same UDP port 47800" in e.value.reason


def test_ingest_and_publish_clash_given_by_flags_names_the_flag():
    with pytest.raises(ConfigError) as e:
        apply_overrides(DaemonConfig(), publish="127.0.0.1:47800")  # the default ingest is 0.0.0.0:47800
    assert e.value.source == "command line" and e.value.key == "--publish"
    assert "0.0.0.0:47800" in e.value.reason and "127.0.0.1:47800" in e.value.reason


@pytest.mark.parametrize("ingest,publish", [
    ("127.0.0.1:0", "127.0.0.1:0"),           # ephemeral ports never clash
    ("127.0.0.1:47800", "127.0.0.2:47800"),   # two specific addresses
    ("0.0.0.0:47800", "[::1]:47800"),         # an IPv4 wildcard and an IPv6 address
    ("0.0.0.0:47800", "0.0.0.0:47810"),
])
def test_ingest_and_publish_that_can_both_bind_are_accepted(ingest, publish):
    cfg = apply_overrides(DaemonConfig(), ingest=ingest, publish=publish)
    assert (cfg.ingest.listen, cfg.publish.listen) == (ingest, publish)


def test_run_exits_2_naming_the_clash_of_ingest_and_publish(capsys):
    assert cli.main(_run_args(ingest="127.0.0.1:47855", publish="127.0.0.1:47855")) == 2
    err = capsys.readouterr().err
    assert "bad configuration" in err and "--publish" in err and "same UDP port 47855" in err


def test_clock_table_sets_the_core_clock_alignment_and_the_engine_uses_it(tmp_path):
    from fusiond.core.clock import ClockConfig
    from fusiond.service.engine import load_engine

    cfg = load_config(_write(tmp_path, "[clock]\nwindow_s = 2\nready_samples = 12\n"))
    assert cfg.clock_config() == ClockConfig(window_s=2.0, ready_samples=12)
    assert isinstance(cfg.clock_config().window_s, float)  # a TOML integer given for a float key is a float
    fusion, _ = load_engine(cfg)  # the filter: no cells to load
    assert fusion.clock_config == ClockConfig(window_s=2.0, ready_samples=12)
    assert load_config(None).clock_config() == ClockConfig()


def test_shipped_sample_clock_table_once_uncommented_holds_the_defaults(tmp_path):
    from fusiond.core.clock import ClockConfig

    text = (REPO / "deploy" / "fusiond.toml").read_text()
    block = text[text.index("# [clock]"):]
    lines = [line.removeprefix("# ") for line in block.splitlines() if line.startswith("# [clock]") or "=" in line]
    cfg = load_config(_write(tmp_path, text.replace(block, "\n".join(lines) + "\n")))
    assert len(cfg.clock) == len(ClockConfig.__dataclass_fields__)  # every key is in the sample
    assert cfg.clock_config() == ClockConfig()  # with the values the code uses
