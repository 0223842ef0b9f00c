"""The Foxglove / Lichtblick layout for a run log: every panel a user needs, set up.

``stlstm-log layout FILE.json`` writes it (Foxglove and Lichtblick: Layouts > Import from
file). It is the app's own layout format (``configById`` + the mosaic ``layout`` tree,
``globalVariables``, ``playbackConfig``, ``userNodes``) with the built-in panel types both
apps share (``Image``, ``Plot``, ``StateTransitions``, ``RosOut``, ``RawMessages``):

- the camera image (``/camera/image``) and the model-input frame (``/model/input``);
- steering: the model's raw output, the commanded angle after the envelope and the clamp
  (``/control/command``'s limits), and the angle as decoded off the bus;
- the envelope state over time (and whether the command is active);
- the decoded CAN signals (``/can/STEERING_CMD``, ``/can/STEERING_STATUS``);
- latency (frame capture to command sent, in the log and as the status frame carries it) and
  the inference and preprocessing stages, all in ms (one unit per axis);
- the log panel (``/log``: faults, drops, bus trouble).

Every message path here names a topic and field the recorder writes; the tests check each one
against the schemas (``tests/runtime/test_foxglove_layout.py``).
"""

from __future__ import annotations

import errno
import json
from pathlib import Path
from typing import Any

from ..core.errors import StlstmError, not_a_regular_file
from .can_topics import decoded_topic

# The DBC message names the runtime needs (``can_tx.COMMAND_MESSAGE`` / ``STATUS_MESSAGE``; not
# imported from there so that writing a layout does not load python-can's bus side).
COMMAND_TOPIC = decoded_topic("STEERING_CMD")
STATUS_TOPIC = decoded_topic("STEERING_STATUS")

Panel = dict[str, Any]


def _plot(
    title: str,
    series: list[tuple[str, str]],
    min_y: float | None = None,
    max_y: float | None = None,
) -> Panel:
    paths = [
        {"value": path, "label": label, "enabled": True, "timestampMethod": "receiveTime"}
        for path, label in series
    ]
    config: Panel = {
        "foxglovePanelTitle": title,
        "paths": paths,
        "showLegend": True,
        "legendDisplay": "top",
        "showPlotValuesInLegend": True,
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "isSynced": True,
        "xAxisVal": "timestamp",
        "sidebarDimension": 240,
    }
    if min_y is not None:
        config["minYValue"] = min_y
    if max_y is not None:
        config["maxYValue"] = max_y
    return config


def _split(direction: str, first: Any, second: Any, percent: float) -> dict[str, Any]:
    return {"direction": direction, "first": first, "second": second, "splitPercentage": percent}


PANELS: dict[str, Panel] = {
    "Image!camera": {
        "foxglovePanelTitle": "Camera (/camera/image, capture time)",
        "imageMode": {"imageTopic": "/camera/image"},
    },
    "Image!model_input": {
        "foxglovePanelTitle": "Model input (/model/input, lossless)",
        "imageMode": {"imageTopic": "/model/input"},
    },
    "Plot!steering": _plot(
        "Steering angle (deg)",
        [
            ("/model/output.steering_deg", "model output"),
            ("/control/command.angle_deg", "commanded (after the envelope)"),
            ("/control/command.clamp_max_deg", "clamp +"),
            ("/control/command.clamp_min_deg", "clamp -"),
            (f"{COMMAND_TOPIC}.STEER_ANGLE_CMD", "on the bus (STEER_ANGLE_CMD)"),
        ],
    ),
    "StateTransitions!envelope": {
        "foxglovePanelTitle": "Envelope state",
        "paths": [
            {"value": "/control/command.state_name", "timestampMethod": "receiveTime"},
            {"value": f"{STATUS_TOPIC}.STATE_name", "timestampMethod": "receiveTime"},
            {"value": f"{COMMAND_TOPIC}.STEER_ACTIVE", "timestampMethod": "receiveTime"},
        ],
        "isSynced": True,
    },
    "Plot!can": _plot(
        "Decoded CAN signals",
        [
            (f"{COMMAND_TOPIC}.STEER_ACTIVE", "STEER_ACTIVE"),
            (f"{COMMAND_TOPIC}.COUNTER", "STEERING_CMD COUNTER"),
            (f"{STATUS_TOPIC}.STATE", "STATE"),
            (f"{STATUS_TOPIC}.FAULTS", "FAULTS (bits)"),
            (f"{STATUS_TOPIC}.DROPPED_FRAMES", "DROPPED_FRAMES"),
        ],
    ),
    "Plot!latency": _plot(
        "Latency, frame capture to command sent (ms)",
        [
            ("/timing.latency_ms", "latency (log)"),
            (f"{STATUS_TOPIC}.LATENCY_MS", "LATENCY_MS (on the bus)"),
            ("/timing.infer_ms", "inference (ms)"),
            ("/timing.preprocess_ms", "preprocessing (ms)"),
        ],
        min_y=0,
    ),
    "RawMessages!status": {
        "foxglovePanelTitle": "Status",
        "topicPath": "/status",
        "diffEnabled": False,
        "diffMethod": "custom",
        "diffTopicPath": "",
        "showFullMessageForDiff": False,
    },
    "RosOut!log": {"foxglovePanelTitle": "Log (/log)", "searchTerms": [], "minLogLevel": 1},
}

# Left: the two images over the log; right: the plots over the state and the raw status.
MOSAIC = _split(
    "row",
    _split("column", _split("column", "Image!camera", "Image!model_input", 60), "RosOut!log", 70),
    _split(
        "column",
        _split("column", "Plot!steering", "StateTransitions!envelope", 65),
        _split("row", _split("column", "Plot!can", "Plot!latency", 50), "RawMessages!status", 70),
        55,
    ),
    38,
)


def foxglove_layout() -> dict[str, Any]:
    """The layout, as Foxglove / Lichtblick export and import it."""
    return {
        "configById": json.loads(json.dumps(PANELS)),
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": json.loads(json.dumps(MOSAIC)),
    }


def mosaic_panels(node: Any) -> list[str]:
    """The panel ids in a mosaic tree, left to right."""
    if isinstance(node, str):
        return [node]
    return mosaic_panels(node["first"]) + mosaic_panels(node["second"])


def layout_paths(layout: dict[str, Any]) -> list[str]:
    """Every topic or message path the layout's panels read."""
    out: list[str] = []
    for config in layout["configById"].values():
        out += [p["value"] for p in config.get("paths", [])]
        if "imageMode" in config:
            out.append(config["imageMode"]["imageTopic"])
        if "topicPath" in config:
            out.append(config["topicPath"])
    return out


class LayoutExistsError(StlstmError, FileExistsError):
    """The layout file exists and ``force`` was not given."""


def write_layout(path: str | Path, force: bool = False) -> Path:
    """Write the layout as JSON to ``path``; an existing file is refused (one line) unless
    ``force``."""
    path = Path(path)
    if (why := not_a_regular_file(path)) is not None:  # a FIFO: opening it would wait forever
        raise OSError(errno.EINVAL, f"{why}; the layout is written to a file")
    text = json.dumps(foxglove_layout(), indent=2) + "\n"
    if force:
        path.write_text(text)
        return path
    try:
        with open(path, "x") as f:
            f.write(text)
    except FileExistsError:
        raise LayoutExistsError(f"{path}: exists; pass --force to replace it") from None
    return path
