"""The one place ORT sessions are built."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from stlstm.runtime.core.config import SessionConfig
from stlstm.runtime.session import (
    ModelFileError,
    build_session,
    session_options,
    warm_up,
    zero_feeds,
)
from tests.onnx_fixtures import write_mean_model


def test_options_follow_the_config():
    opts = session_options(SessionConfig(intra_op_threads=3, graph_optimization="basic"))
    assert opts.intra_op_num_threads == 3
    assert opts.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    assert opts.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL
    assert session_options(SessionConfig()).intra_op_num_threads == 2


def test_build_and_warm_up(tmp_path):
    session = build_session(write_mean_model(tmp_path), SessionConfig())
    feeds = zero_feeds(session)
    assert feeds["clip_u8"].shape == (1, 3, 16, 32, 3) and feeds["clip_u8"].dtype == np.uint8
    warm_up(session, 2)
    out = session.run(None, feeds)[0]
    assert out.shape == (1, 1) and out[0, 0] == pytest.approx(-30.0)


def test_missing_and_unloadable_files(tmp_path):
    with pytest.raises(ModelFileError, match="not found"):
        build_session(tmp_path / "nope.onnx", SessionConfig())
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x08\x07this is no model")
    with pytest.raises(ModelFileError, match=r"junk.onnx: onnxruntime cannot load it"):
        build_session(junk, SessionConfig())


def test_in_memory_models_and_what_the_profiler_and_exporter_ask_for(tmp_path):
    """Bytes load like files; the profile and the optimised graph land where the config says;
    the memory arena follows the config."""
    data = write_mean_model(tmp_path).read_bytes()
    prefix, optimized = tmp_path / "prof", tmp_path / "optimized.onnx"
    config = SessionConfig(
        profile_prefix=str(prefix), optimized_model_path=str(optimized), mem_arena=False
    )
    assert session_options(config).enable_cpu_mem_arena is False
    assert session_options(SessionConfig()).enable_cpu_mem_arena is True
    session = build_session(data, config)
    session.run(None, zero_feeds(session))
    profile = session.end_profiling()
    assert profile.startswith(str(prefix)) and '"model_run"' in Path(profile).read_text()
    assert optimized.stat().st_size > 0
    with pytest.raises(ModelFileError, match="my graph: onnxruntime cannot load it"):
        build_session(b"\x08\x07no model", SessionConfig(), source="my graph")
