"""The run log read the way Foxglove Studio reads it, by code no one here wrote: the TypeScript
``@mcap/core`` indexed reader and Foxglove Studio's own ``parseJsonSchema`` (its 1.48.0 bundle),
through ``tools/viewer_check/check.mjs``. Needs node and the pinned npm packages
(``bash tools/viewer_check.sh`` installs them); skipped without them."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from mcap.writer import Writer

from stlstm.runtime.log.recover import recover
from tests.log_fixtures import killed_run_log, write_run_log

ROOT = Path(__file__).resolve().parents[3]
CHECK = ROOT / "tools" / "viewer_check" / "check.mjs"
INSTALLED = (
    ROOT / "tools" / "viewer_check" / "node_modules" / "@foxglove" / "studio-base"
).is_dir()

pytestmark = pytest.mark.skipif(
    shutil.which("node") is None or not INSTALLED,
    reason="node or tools/viewer_check's npm packages missing (bash tools/viewer_check.sh)",
)


def viewer_check(*paths: Path) -> list[dict]:
    done = subprocess.run(
        ["node", str(CHECK), *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    results = [json.loads(line) for line in done.stdout.splitlines() if line.strip()]
    assert len(results) == len(paths), done.stderr
    assert done.returncode == (0 if all(r["ok"] for r in results) else 1), done.stderr
    return results


def test_a_run_log_and_a_recovered_killed_one_open_with_every_schema_parsed(tmp_path):
    run = write_run_log(tmp_path / "run", frames=20)
    killed = killed_run_log(tmp_path / "kill", min_bytes=300_000)
    recovered = tmp_path / "recovered.mcap"
    recover(killed, recovered)
    ok_run, killed_result, ok_recovered = viewer_check(run, killed, recovered)
    for result in (ok_run, ok_recovered):
        assert result["ok"], result["problems"]
        assert {"/control/command", "/can/STEERING_CMD", "/camera/image"} <= set(result["topics"])
        assert all(
            v.startswith(("parsed by Foxglove", "protobuf")) for v in result["schemas"].values()
        )
        assert len(result["schemas"]) == 10
        # the state's names as Foxglove shows them: constants of its message types
        assert result["enums"]["stlstm.Status.ACTIVE"] == 1
        assert result["enums"]["stlstm.Command.before.FAULT"] == 2
        assert result["enums"]["stlstm.can.STEERING_STATUS.STOPPED"] == 4
    # what a user got before recovering: the indexed reader refuses the killed file
    assert not killed_result["ok"] and "cannot read" in killed_result["problems"][0]


def test_the_check_refuses_a_value_that_does_not_fit_its_type(tmp_path):
    """The check can fail: a monotonic ns count in an enum (uint32) field, a float64 that is
    not exact."""
    path = tmp_path / "big.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = {
            "type": "object",
            "properties": {
                "state": {"type": "integer", "oneOf": [{"const": 0, "title": "INIT"}]},
                "t_ns": {"type": "number"},
            },
        }
        sid = writer.register_schema("x.Big", "jsonschema", json.dumps(schema).encode())
        cid = writer.register_channel("/big", "json", sid)
        writer.add_message(
            cid, log_time=1, data=b'{"state": 463000000000, "t_ns": 1}', publish_time=1
        )
        writer.add_message(
            cid, log_time=2, data=b'{"state": 0, "t_ns": 1700000000000000000}', publish_time=2
        )
        writer.finish()
    (result,) = viewer_check(path)
    assert not result["ok"]
    assert any("/big.state" in p and "uint32" in p for p in result["problems"])
    assert any("/big.t_ns" in p and "float64" in p for p in result["problems"])


def test_the_check_refuses_a_type_union(tmp_path):
    """The check can fail: Foxglove's parser on a nullable union (what the logs had before)."""
    path = tmp_path / "union.mcap"
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = {"type": "object", "properties": {"steering_deg": {"type": ["number", "null"]}}}
        sid = writer.register_schema("old.ModelOutput", "jsonschema", json.dumps(schema).encode())
        cid = writer.register_channel("/model/output", "json", sid)
        writer.add_message(cid, log_time=1, data=b'{"steering_deg": null}', publish_time=1)
        writer.finish()
    (result,) = viewer_check(path)
    assert not result["ok"]
    assert any("steering_deg" in p for p in result["problems"]), result["problems"]
