"""The commands behave like python-can's and can-utils': ``--version`` everywhere, help that
documents every flag with its default, exit 2 for usage and 1 for a run that cannot start or
fails (``stlstm.runtime.core.errors``), the bus picked
the way python-can picks it (``--can-context``, ``--bitrate``, ``--fd``, ``--can-arg``) and a
DBC of one's own (``--dbc``), checked by name and layout."""

from __future__ import annotations

import argparse
import importlib.metadata
import json

import can
import pytest

from stlstm.runtime import cli
from stlstm.runtime.can_tx import CanSetupError, SteeringDbc, resolve_bus_config
from stlstm.runtime.core.config import DEFAULT_DBC_PATH, CanConfig, ConfigError, EnvelopeConfig
from stlstm.runtime.core.contract import package_version
from stlstm.runtime.hil import harness
from stlstm.runtime.log.reader import read_log
from stlstm.runtime.log.writer import METADATA_CONFIG
from tests.log_fixtures import write_run_log
from tests.onnx_fixtures import write_mean_model
from tests.runtime_helpers import unique_channel

# every console script the installed package declares (pyproject's [project.scripts])
SCRIPTS = {
    e.name: e
    for e in importlib.metadata.distribution("stlstm").entry_points
    if e.group == "console_scripts"
}


def test_the_commands_are_found():
    assert {"stlstm-run", "stlstm-hil", "stlstm-log", "stlstm-replay"} <= set(SCRIPTS)


def _needs_torch(script: str) -> bool:
    return SCRIPTS[script].module.startswith(("stlstm.models", "stlstm.export"))


@pytest.mark.parametrize(
    "script",
    [
        pytest.param(name, marks=[pytest.mark.torch] if _needs_torch(name) else [])
        for name in sorted(SCRIPTS)
    ],
)
def test_every_command_has_version(script, capsys):
    main = SCRIPTS[script].load()
    try:
        rc = main(["--version"])
    except SystemExit as exc:
        rc = exc.code
    assert rc in (0, None)
    assert capsys.readouterr().out.strip() == f"{script} (stlstm {package_version()})"


@pytest.mark.parametrize(
    "parser", [cli.build_parser(), harness.build_parser()], ids=["stlstm-run", "stlstm-hil"]
)
def test_every_flag_is_documented_with_its_default(parser):
    text = parser.format_help()
    assert "``" not in text and "exit status:" in text
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help, f"{action.option_strings}: no help"
        shown = action.default not in (None, False, [], argparse.SUPPRESS) and action.nargs != 0
        if shown:
            assert "default" in parser._get_formatter()._format_action(action), (
                action.option_strings
            )


def test_help_shows_the_values():
    text = " ".join(cli.build_parser().format_help().split())
    assert "intra-op threads (0: onnxruntime's default) (default: 2)" in text
    env = EnvelopeConfig()
    assert f"angle signal encodes) (default: {env.max_angle_deg})" in text  # the clamp
    assert f"inactive command (default: {env.stale_after_periods})" in text  # the deadline
    assert "exit status: 0 the run ended as asked (max frames" in text
    assert "1 it could not start (model refused" in text and "130 interrupted" in text


@pytest.mark.parametrize(
    "argv",
    [
        ["--max-frames", "-3"],
        ["--duration", "-1"],
        ["--bitrate", "0"],
        ["--can-arg", "novalue"],
        ["--no-such-flag"],
    ],
)
def test_a_usage_error_is_exit_2_one_line(argv, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("stlstm-run: error:")


def test_a_data_bitrate_without_fd_is_a_usage_error(capsys):
    assert cli.main(["--data-bitrate", "2000000", "--no-mcap"]) == 2
    assert "--fd" in capsys.readouterr().err


def test_the_bus_is_picked_the_python_can_way(monkeypatch):
    monkeypatch.setattr(can.util, "CONFIG_FILES", [])
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv(
        "CAN_CONFIG_car", json.dumps({"interface": "virtual", "channel": "car0", "bitrate": 250000})
    )
    car = resolve_bus_config(None, None, context="car")
    assert (car["interface"], car["channel"], car["bitrate"]) == ("virtual", "car0", 250000)
    assert resolve_bus_config(None, None)["channel"] == "vcan0"  # no context: not that section
    given = resolve_bus_config(
        None,
        "can1",
        context="car",
        bitrate=500000,
        fd=True,
        data_bitrate=2000000,
        bus_args=(("receive_own_messages", "true"), ("serial", "1234")),
    )
    assert given["channel"] == "can1" and given["bitrate"] == 500000  # flags win
    assert given["fd"] is True and given["data_bitrate"] == 2000000
    assert given["receive_own_messages"] is True and given["serial"] == 1234  # python-can's cast


def test_a_run_opens_the_bus_from_its_context_with_the_backend_options(tmp_path, monkeypatch):
    monkeypatch.setattr(can.util, "CONFIG_FILES", [])
    channel = unique_channel("ctx")
    monkeypatch.setenv("CAN_CONFIG_bench", json.dumps({"interface": "virtual", "channel": channel}))
    opened: list[dict] = []
    real_bus = can.Bus

    def spy(**kwargs):
        opened.append(kwargs)
        return real_bus(**kwargs)

    monkeypatch.setattr(can, "Bus", spy)
    path = write_run_log(
        tmp_path,
        frames=4,
        bus=(
            "--can-context",
            "bench",
            "--bitrate",
            "500000",
            "--fd",
            "--can-arg",
            "receive_own_messages=false",
            "--can-arg",
            "rx_queue_size=64",
        ),
    )
    assert opened and opened[0] == {
        "interface": "virtual",
        "channel": channel,
        "bitrate": 500000,
        "fd": True,
        "receive_own_messages": False,
        "rx_queue_size": 64,
    }
    log = read_log(path)
    assert {f["channel"] for f in log.topic("/can/tx")} == {channel}
    assert "500000" in log.metadata[METADATA_CONFIG]["can.resolved"]
    assert json.loads(log.metadata[METADATA_CONFIG]["can.context"]) == "bench"


def test_a_dbc_of_ones_own_with_other_ids(tmp_path):
    dbc = tmp_path / "car.dbc"
    dbc.write_text(DEFAULT_DBC_PATH.read_text().replace("740", "512"))
    log = read_log(write_run_log(tmp_path, frames=4, extra=("--dbc", str(dbc))))
    assert {f["id"] for f in log.topic("/can/tx")} == {512, 741}
    assert {m["id"] for m in log.topic("/can/STEERING_CMD")} == {512}


@pytest.mark.parametrize(
    ("change", "said"),
    [
        (("SG_ FAULTS_EXT : 48|8@1+", "SG_ OTHER_BITS : 48|8@1+"), "missing signals FAULTS_EXT"),
        (("BO_ 741 STEERING_STATUS", "BO_ 741 STEER_STATUS"), "no message STEERING_STATUS"),
        (("SG_ COUNTER : 20|4@1+", "SG_ COUNTER : 20|3@1+"), "COUNTER is 3 bits"),
        (("BO_ 741 STEERING_STATUS", "BO_ 740 STEERING_STATUS"), None),
    ],
)
def test_a_dbc_without_what_the_runtime_needs_is_refused(tmp_path, change, said, capsys):
    dbc = tmp_path / "bad.dbc"
    dbc.write_text(DEFAULT_DBC_PATH.read_text().replace(*change))
    with pytest.raises(CanSetupError) as err:
        SteeringDbc(dbc)
    assert str(dbc) in str(err.value) and (said is None or said in str(err.value)), err.value
    model = write_mean_model(tmp_path / "m")
    assert (
        cli.main(
            ["--model", str(model), "--no-mcap", "--can-interface", "virtual", "--dbc", str(dbc)]
        )
        == 1
    )
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"stlstm-run: error: {dbc}")


def test_backend_option_names_are_checked():
    with pytest.raises(ConfigError, match="not a backend option"):
        CanConfig(bus_args=(("9lives", "1"),))


def _one_error_line(capsys) -> str:
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_python_cans_flag_names_and_the_old_ones_give_the_same_bus():
    parser = cli.build_parser()
    short = parser.parse_args(
        ["-i", "virtual", "-c", "x", "-b", "500000", "--fd", "--data_bitrate", "2000000"]
    )
    long = parser.parse_args(
        [
            "--interface",
            "virtual",
            "--channel",
            "x",
            "--bitrate",
            "500000",
            "--fd",
            "--data-bitrate",
            "2000000",
        ]
    )
    old = parser.parse_args(
        [
            "--can-interface",
            "virtual",
            "--can-channel",
            "x",
            "--bitrate",
            "500000",
            "--fd",
            "--data-bitrate",
            "2000000",
        ]
    )
    assert vars(short) == vars(long) == vars(old)
    assert (short.can_interface, short.can_channel, short.bitrate) == ("virtual", "x", 500000)


def test_stlstm_run_with_python_cans_short_flags(tmp_path, capsys):
    model = write_mean_model(tmp_path / "m")
    channel = unique_channel("short")
    assert (
        cli.main(
            [
                "--model",
                str(model),
                "-i",
                "virtual",
                "-c",
                channel,
                "--max-frames",
                "20",
                "--no-mcap",
                "--fast",
            ]
        )
        == 0
    ), capsys.readouterr().err
    assert "frames 20" in capsys.readouterr().out


@pytest.mark.parametrize("flag", ["-i", "--interface", "--can-interface"])
def test_an_interface_python_can_does_not_know_is_refused_at_parse_time(flag, capsys):
    assert cli.main([flag, "nosuch", "--no-mcap"]) == 2
    line = _one_error_line(capsys)
    assert line.startswith(
        "stlstm-run: error: argument -i/--interface/--can-interface: "
        "'nosuch': not a python-can interface"
    )
    assert "socketcan" in line and "virtual" in line


def test_an_unknown_can_context_is_refused_in_one_line(tmp_path, monkeypatch, capsys):
    canrc = tmp_path / "canrc"
    canrc.write_text("[car]\ninterface = virtual\nchannel = car0\n")
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(canrc)])
    monkeypatch.delenv("CAN_CONFIG_nosuch", raising=False)
    assert cli.main(["--can-context", "nosuch", "--no-mcap"]) == 2
    line = _one_error_line(capsys)
    assert "argument --can-context: 'nosuch': no section [nosuch]" in line and str(canrc) in line
    assert cli.build_parser().parse_args(["--can-context", "car"]).can_context == "car"
    monkeypatch.setenv("CAN_INTERFACE_bench2", "virtual")  # a context of the environment
    assert cli.build_parser().parse_args(["--can-context", "bench2"]).can_context == "bench2"


def test_the_hil_bench_takes_python_cans_channel_flag():
    assert harness.build_parser().parse_args(["-c", "vcan7"]).channel == "vcan7"
