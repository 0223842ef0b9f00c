"""Tests of data specs (stlstm.runtime.data.spec)."""

from __future__ import annotations

from pathlib import Path

import pytest

from stlstm.runtime.data.base import DataError
from stlstm.runtime.data.spec import DataSpec, load_drives, parse_data_spec
from tests.fixtures_data import write_comma_fixture, write_udacity_fixture


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("synthetic", DataSpec("synthetic", "", 6000, 0)),
        ("synthetic:300", DataSpec("synthetic", "", 300, 0)),
        ("synthetic:300:7", DataSpec("synthetic", "", 300, 7)),
        ("udacity:/data/sim", DataSpec("udacity", "/data/sim")),
        ("comma:/data/comma:odd/root", DataSpec("comma", "/data/comma:odd/root")),
    ],
)
def test_parse(text: str, expected: DataSpec) -> None:
    assert parse_data_spec(text) == expected
    assert parse_data_spec(str(expected)) == expected


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("imagenet:/x", "unknown kind 'imagenet'"),
        ("synthetic:abc", "N must be an integer, found 'abc'"),
        ("synthetic:0", "N must be >= 1"),
        ("synthetic:10:x", "SEED must be an integer"),
        ("synthetic:10:1:2", "too many fields"),
        ("udacity:", "udacity needs a PATH"),
        ("", "empty"),
    ],
)
def test_bad_spec_names_spec_and_forms(text: str, why: str) -> None:
    with pytest.raises(DataError) as exc:
        parse_data_spec(text)
    msg = str(exc.value)
    assert why in msg
    assert repr(text) in msg and "accepted forms: synthetic[:N[:SEED]]" in msg


def test_load_synthetic() -> None:
    drives = load_drives("synthetic:1600:3")
    assert [len(d) for d in drives] == [1500, 100]
    assert (
        load_drives(DataSpec("synthetic", n_frames=1600, seed=3))[1].steering_deg[5]
        == (drives[1].steering_deg[5])
    )


def test_load_udacity_csv_or_folder(tmp_path: Path) -> None:
    csv_path = write_udacity_fixture(tmp_path, n_frames=6, gap_at=2)
    assert [len(d) for d in load_drives(f"udacity:{csv_path}")] == [2, 4]
    assert [len(d) for d in load_drives(f"udacity:{tmp_path}")] == [2, 4]


def test_load_comma(tmp_path: Path) -> None:
    root = write_comma_fixture(tmp_path, n_frames=9)
    assert [len(d) for d in load_drives(f"comma:{root}")] == [9]


def test_load_missing_path(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"driving_log.csv"):
        load_drives(f"udacity:{tmp_path / 'nope'}")
