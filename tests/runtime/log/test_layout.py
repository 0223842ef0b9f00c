"""The shipped Foxglove / Lichtblick layout: every panel the docs list, every message path it
reads a topic and field the recorder writes (checked against the schemas and a real run)."""

from __future__ import annotations

import json

import pytest

from stlstm.runtime import cli
from stlstm.runtime.can_tx import SteeringDbc
from stlstm.runtime.core.config import DEFAULT_DBC_PATH
from stlstm.runtime.log import cli as log_cli
from stlstm.runtime.log.can_topics import CanTopics
from stlstm.runtime.log.layout import foxglove_layout, layout_paths, mosaic_panels
from stlstm.runtime.log.reader import read_log
from stlstm.runtime.log.writer import PROTO_TOPICS, json_schemas
from tests.log_fixtures import write_run_log

SCHEMAS = {**json_schemas(), **CanTopics(SteeringDbc(DEFAULT_DBC_PATH).db).schemas()}


def split_path(path: str) -> tuple[str, str | None]:
    """``/topic.field`` -> (topic, field); a bare topic -> (topic, None)."""
    topic, _, name = path.partition(".")
    return topic, name or None


def test_every_panel_is_in_the_mosaic_once():
    layout = foxglove_layout()
    panels = mosaic_panels(layout["layout"])
    assert sorted(panels) == sorted(layout["configById"]) and len(set(panels)) == len(panels)
    kinds = {p.split("!")[0] for p in panels}
    assert {"Image", "Plot", "StateTransitions", "RosOut"} <= kinds


def test_every_path_names_a_field_the_recorder_writes():
    paths = layout_paths(foxglove_layout())
    assert len(paths) >= 15
    for path in paths:
        topic, name = split_path(path)
        if name is None:
            assert topic in SCHEMAS or topic in PROTO_TOPICS, path
            continue
        assert topic in SCHEMAS, path
        assert name in SCHEMAS[topic][1]["properties"], path


def test_the_asked_panels_are_there():
    paths = set(layout_paths(foxglove_layout()))
    assert {"/camera/image", "/model/input"} <= paths  # camera image, model input
    assert {
        "/model/output.steering_deg",
        "/control/command.angle_deg",  # output vs command
        "/control/command.clamp_max_deg",
        "/control/command.clamp_min_deg",
    } <= paths
    assert "/control/command.state_name" in paths  # envelope state over time
    assert any(p.startswith("/can/STEERING_CMD.") for p in paths)  # decoded CAN
    assert any(p.startswith("/can/STEERING_STATUS.") for p in paths)
    assert "/timing.latency_ms" in paths  # latency
    configs = foxglove_layout()["configById"]
    assert any(k.startswith("RosOut") for k in configs)  # the log panel (/log)


def test_the_plotted_fields_are_in_a_real_run(tmp_path):
    """Against the messages of a real run: each plotted field present (a number) in some
    message of its topic, the clamp the run was given."""
    log = read_log(write_run_log(tmp_path, frames=10))
    for path in layout_paths(foxglove_layout()):
        topic, name = split_path(path)
        messages = log.topic(topic)
        assert messages, topic
        if name is not None:
            assert any(m.get(name) is not None for m in messages), path
    command = log.topic("/control/command")[0]
    assert command["clamp_max_deg"] == 300 and command["clamp_min_deg"] == -300


@pytest.mark.parametrize("write", ["stlstm-log", "stlstm-run"])
def test_the_commands_write_it(tmp_path, write, capsys):
    out = tmp_path / "layout.json"
    if write == "stlstm-log":
        assert log_cli.main(["layout", str(out)]) == 0
    else:
        assert cli.main(["--write-layout", str(out)]) == 0
    assert json.loads(out.read_text()) == foxglove_layout()
    assert str(out) in capsys.readouterr().out


@pytest.mark.parametrize("write", ["stlstm-log", "stlstm-run"])
def test_an_existing_file_is_refused_without_force(tmp_path, write, capsys):
    out = tmp_path / "layout.json"
    out.write_text("mine")

    def run(*extra: str) -> int:
        if write == "stlstm-log":
            return log_cli.main(["layout", str(out), *extra])
        return cli.main(["--write-layout", str(out), *extra])

    assert run() == 1
    err = capsys.readouterr().err
    assert "exists" in err and "--force" in err and err.count("\n") == 1
    assert out.read_text() == "mine"
    assert run("--force") == 0
    assert json.loads(out.read_text()) == foxglove_layout()


def test_one_unit_per_plot_axis():
    """No plot mixes ns with ms (or anything with anything): each series' unit from its path."""
    for panel in foxglove_layout()["configById"].values():
        units = {
            p["value"].rsplit("_", 1)[-1]
            for p in panel.get("paths", [])
            if p["value"].rsplit("_", 1)[-1] in ("ns", "ms", "s", "MS")
        }
        assert len({u.lower() for u in units}) <= 1, panel["foxglovePanelTitle"]
