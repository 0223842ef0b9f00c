"""Run logs for the log tests (made by the real ``stlstm-run``), and the viewers' schema rules."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Any

from stlstm.runtime import cli
from tests.onnx_fixtures import write_mean_model
from tests.runtime_helpers import unique_channel

PERMISSIVE = ["--max-rate-deg-s", "100000", "--max-angle-deg", "300"]


def write_run_log(
    folder: Path, frames: int = 30, extra: tuple[str, ...] = (), bus: tuple[str, ...] | None = None
) -> Path:
    """``stlstm-run`` on the synthetic drive with the tiny mean model, python-can's virtual
    bus (or the ``bus`` flags), ``frames`` frames, every topic logged: the log's path."""
    model = write_mean_model(folder / "model", stream=True)
    path = folder / "run.mcap"
    if bus is None:
        bus = ("--can-interface", "virtual", "--can-channel", unique_channel("log"))
    rc = cli.main(
        [
            "--model",
            str(model),
            "--synthetic",
            "--fast",
            "--max-frames",
            str(frames),
            "--mcap",
            str(path),
            *bus,
            *PERMISSIVE,
            *extra,
        ]
    )
    assert rc == 0 and path.is_file()
    return path


def killed_run_log(folder: Path, min_bytes: int = 600_000, timeout_s: float = 120.0) -> Path:
    """A log that ``stlstm-run`` was writing when it got SIGKILL: started as its own process
    (the tiny model, a synthetic drive longer than the run), killed once the file holds
    ``min_bytes`` (several chunks)."""
    model = write_mean_model(folder / "model", stream=True)
    path = folder / "killed.mcap"
    argv = [
        sys.executable,
        "-m",
        "stlstm.runtime.cli",
        "--model",
        str(model),
        "--synthetic",
        "--synthetic-frames",
        "100000",
        "--rate",
        "200",
        "--mcap",
        str(path),
        "--can-interface",
        "virtual",
        "--can-channel",
        unique_channel("kill"),
        *PERMISSIVE,
    ]
    proc = subprocess.Popen(
        argv,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        deadline = time.monotonic() + timeout_s
        while not (path.is_file() and path.stat().st_size >= min_bytes):
            if proc.poll() is not None:
                raise AssertionError(
                    f"stlstm-run ended (exit {proc.returncode}) before the "
                    f"kill: {_text(proc.stderr)[-2000:]}"
                )
            if time.monotonic() > deadline:
                raise AssertionError(f"{path}: not {min_bytes} bytes within {timeout_s} s")
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stderr is not None:
            proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    return path


def _text(stream: IO[bytes] | None) -> str:
    return stream.read().decode(errors="replace") if stream is not None else ""


# ---------------------------------------------------------------- the viewers' schema rules

# Lichtblick's parseJsonSchema (packages/mcap-support/src/parseJsonSchema.ts, MPL-2.0), the
# stricter of the two Foxglove-family parsers (Foxglove Studio 1.48 also takes a ``oneOf`` of
# numeric constants; Lichtblick does not), rule for rule: the root and every nested object must
# say "type": "object" and have properties; each property has exactly one type among these; an
# array's items one of boolean, string (no contentEncoding), number, integer, object; a string's
# contentEncoding nothing or base64. The real Foxglove parser runs in test_viewer_check.py.
_FIELD_TYPES = ("boolean", "string", "number", "integer", "object", "array")
_ITEM_TYPES = ("boolean", "string", "number", "integer", "object")


def lichtblick_schema_problems(schema: dict[str, Any], where: str = "") -> list[str]:
    """What Lichtblick's parseJsonSchema would throw on (empty: it parses)."""
    if schema.get("type") != "object":
        got = json.dumps(schema.get("type"))
        return [f'{where or "root"}: Expected "type": "object", got {got}']
    props = schema.get("properties")
    if not isinstance(props, dict):
        return [f"{where or 'root'}: an object without properties"]
    problems: list[str] = []
    for name, field in props.items():
        path = f"{where}.{name}" if where else name
        kind = field.get("type")
        if kind not in _FIELD_TYPES:
            problems.append(f"{path}: Unsupported object field type {json.dumps(kind)}")
        elif kind == "string" and field.get("contentEncoding") not in (None, "base64"):
            problems.append(f"{path}: Unsupported contentEncoding")
        elif kind == "object":
            problems += lichtblick_schema_problems(field, path)
        elif kind == "array":
            items = field.get("items", {})
            item_kind = items.get("type")
            if item_kind not in _ITEM_TYPES:
                problems.append(f"{path}: Unsupported array item type {json.dumps(item_kind)}")
            elif item_kind == "string" and items.get("contentEncoding") is not None:
                problems.append(f"{path}: Unsupported contentEncoding for array item")
            elif item_kind == "object":
                problems += lichtblick_schema_problems(items, path)
    return problems
