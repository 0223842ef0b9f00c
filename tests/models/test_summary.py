"""stlstm-models: parameter and MAC counts against hand-computed figures."""

from __future__ import annotations

import json

import pytest

from stlstm.models.registry import PRESETS, STLSTM_PRESETS, build_model
from stlstm.models.summary import all_costs, main, model_cost


def test_hotz_paper_by_hand():
    c = model_cost("hotz", "paper")
    convs = (40 * 80 * 16 * 3 * 8 * 8) + (20 * 40 * 32 * 16 * 5 * 5) + (10 * 20 * 64 * 32 * 5 * 5)
    assert c.macs_per_clip == convs + 12_800 * 512 + 512
    params = (16 * 3 * 64 + 16) + (32 * 16 * 25 + 32) + (64 * 32 * 25 + 64)
    params += 12_800 * 512 + 512 + 512 + 1
    assert c.params == params
    assert c.weights_fp32_mb == pytest.approx(params * 4 / 1e6)
    assert c.stream_tail_macs == 0 and c.stream_head_macs == c.macs_per_clip


def test_stlstm_tiny_by_hand():
    cfg = STLSTM_PRESETS["tiny"]
    hw, f, k2 = cfg.height_px * cfg.width_px, cfg.filters, cfg.kernel**2
    conv_x = [hw * 4 * f * cin * k2 for cin in (3, f, f, f)]
    conv_h = hw * 4 * f * f * k2
    conv3d = (cfg.height_px - 2) * (cfg.width_px - 2) * 3 * f * 27
    dense = cfg.flat_features * cfg.dense_units + cfg.dense_units
    c = model_cost("stlstm", "tiny")
    assert c.macs_per_clip == 3 * sum(conv_x) + 2 * 4 * conv_h + conv3d + dense
    # Streaming split: the head is one step with state + the head; head + tail = the clip.
    assert c.stream_head_macs == sum(conv_x) + 4 * conv_h + conv3d + dense
    assert c.stream_head_macs + c.stream_tail_macs == c.macs_per_clip


@pytest.mark.parametrize(
    "model,preset", [("stlstm", "tiny"), ("stlstm", "edge"), ("pilotnet", "paper")]
)
def test_params_match_the_built_model(model, preset):
    net = build_model(model, preset)
    assert model_cost(model, preset).params == sum(p.numel() for p in net.parameters())


def test_every_preset_listed_and_paper_dominated_by_dense():
    costs = {(c.model, c.preset): c for c in all_costs()}
    assert set(costs) == {(m, p) for m in PRESETS for p in PRESETS[m]}
    paper = costs[("stlstm", "paper")]
    assert paper.params > 75_000_000  # the flatten -> Dense 512 layer of docs/design.md
    assert costs[("stlstm", "edge")].params < paper.params / 10


def test_cli(tmp_path, capsys):
    js = tmp_path / "models.json"
    assert main(["--model", "hotz", "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "| hotz | paper | 160×320×1 | 6,621,809 |" in out
    rows = json.loads(js.read_text())
    assert [r["preset"] for r in rows] == ["paper", "tiny"]
    assert main(["--model", "resnet"]) == 2
    assert "stlstm-models: error: unknown model 'resnet'" in capsys.readouterr().err


def test_cli_unwritable_json_is_one_line(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    target = tmp_path / "file" / "costs.json"
    assert main(["--model", "hotz", "--json", str(target)]) == 1  # an output refused
    err = capsys.readouterr().err
    assert err.startswith("stlstm-models: error:") and err.count("\n") == 1
    assert str(target) in err
