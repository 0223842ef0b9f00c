"""The HIL harness's picture (``runtime/hil/harness.py``): the bench draws its run's log as
``run.png`` beside ``run.mcap``, and a missing log is a note, never a failed bench."""

from __future__ import annotations

import pytest

from stlstm.runtime.hil.harness import draw_run
from tests.log_fixtures import write_run_log

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_the_run_log_is_drawn_beside_it(tmp_path):
    pytest.importorskip("matplotlib")  # the train extra's; the edge install notes its absence
    log = write_run_log(tmp_path, frames=20)
    notes: list[str] = []
    png = draw_run(log, notes.append)
    assert png == log.with_suffix(".png") and png.read_bytes()[:8] == PNG_MAGIC
    assert png.stat().st_size > 10_000 and notes == []


def test_no_log_is_a_note_not_a_failure(tmp_path):
    notes: list[str] = []
    assert draw_run(tmp_path / "run.mcap", notes.append) is None
    assert len(notes) == 1 and "run.mcap was not written" in notes[0]
