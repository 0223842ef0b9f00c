"""A source that raises something other than SourceError: the run's error names the source."""

from __future__ import annotations

import pytest

from stlstm.runtime.sources.base import FrameSource
from stlstm.runtime.sources.files import SourceError, SourceReader


class _Broken(FrameSource):
    def __init__(self) -> None:
        super().__init__("broken-cam")

    def describe(self) -> str:
        return "/dev/video9 640x480"

    def _read_internal(self, timeout_s: float):
        raise RuntimeError("driver said no")


def test_a_source_bug_is_a_source_error_that_names_the_source():
    with SourceReader(_Broken()) as reader, pytest.raises(SourceError) as err:
        for _ in range(100):
            reader.mailbox.get(0.1)
    first = str(err.value).splitlines()[0]
    assert "_Broken /dev/video9 640x480" in first and "RuntimeError: driver said no" in first
    assert "perception" not in first
