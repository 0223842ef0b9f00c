"""Typed configuration: validation and the flat form stored in the MCAP metadata."""

from __future__ import annotations

import json

import pytest

from stlstm.runtime.core.config import (
    ConfigError,
    EnvelopeConfig,
    LoopConfig,
    RunConfig,
    SessionConfig,
    SourceConfig,
    envelope_from_flat,
    flatten,
    from_flat,
)


def test_defaults_are_the_documented_ones():
    cfg = RunConfig()
    assert cfg.session.intra_op_threads == 2 and cfg.session.graph_optimization == "all"
    assert cfg.can.interface is None and cfg.can.channel is None  # python-can decides
    assert cfg.source.kind == "synthetic" and cfg.loop.stream
    assert cfg.model_path.endswith("runtime/assets/stlstm-edge.onnx")


def test_flat_round_trip_of_the_envelope():
    env = EnvelopeConfig(
        max_angle_deg=33.0,
        max_rate_deg_per_s=44.0,
        stale_after_periods=1.25,
        recover_after_frames=7,
    )
    flat = RunConfig(loop=LoopConfig(envelope=env)).to_flat()
    assert all(isinstance(v, str) for v in flat.values())
    assert json.loads(flat["loop.envelope.max_angle_deg"]) == 33.0
    assert envelope_from_flat(flat, "loop.envelope.") == env
    assert envelope_from_flat(flatten(LoopConfig(envelope=env))) == env
    assert json.loads(RunConfig().to_json())["session"]["intra_op_threads"] == 2
    loop = LoopConfig(envelope=env, max_frames=9, rt_priority=20)
    assert from_flat(LoopConfig, flatten(loop)) == loop
    assert from_flat(RunConfig, RunConfig(loop=loop).to_flat()) == RunConfig(loop=loop)


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: SessionConfig(graph_optimization="turbo"), "graph_optimization"),
        (lambda: SourceConfig(kind="radar"), "source kind"),
        (lambda: SourceConfig(rate_hz=-1.0), "rate_hz"),
        (lambda: EnvelopeConfig(max_rate_deg_per_s=-1.0), "max_rate_deg_per_s"),
        (
            lambda: EnvelopeConfig(stale_after_periods=1e300),
            r"stale_after_periods 1e\+300: allowed",
        ),
        (lambda: EnvelopeConfig(stale_after_periods=float("inf")), "stale_after_periods inf"),
        (lambda: EnvelopeConfig(stale_after_periods=1.0), r"\(1, 2\] frame periods"),
        (lambda: LoopConfig(max_latency_periods=float("nan")), "max_latency_periods nan"),
        (lambda: LoopConfig(end_commands=0), "end_commands 0"),
        (lambda: SourceConfig(synthetic_seed=-1), "synthetic_seed -1"),
        (lambda: SessionConfig(intra_op_threads=-2), "intra_op_threads -2"),
    ],
)
def test_bad_values_raise_config_error_naming_the_field(make, field):
    with pytest.raises(ConfigError, match=field):
        make()
