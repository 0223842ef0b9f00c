"""Every trainable model and its presets, by name: the one place that maps (model, preset) to a
module, so training, evaluation, export and the tests agree on what a preset is.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from torch import nn

from ..runtime.core.errors import UsageError
from .hotz import HotzCNN, HotzConfig
from .pilotnet import PilotNet, PilotNetConfig
from .stlstm import STLSTM, STLSTMConfig

ModelConfig = STLSTMConfig | HotzConfig | PilotNetConfig  # every model's preset config

STLSTM_PRESETS: dict[str, STLSTMConfig] = {
    # The paper's, at the comma dataset's native 160x320.
    "paper": STLSTMConfig("paper", 160, 320),
    # The edge preset: docs/training-results.md, "Choosing the edge preset", has the measurements.
    "edge": STLSTMConfig("edge", 48, 96, pool=2),
    # For tests and the emulated HIL VM only.
    "tiny": STLSTMConfig("tiny", 16, 32, filters=4, dense_units=32),
}
HOTZ_PRESETS: dict[str, HotzConfig] = {
    "paper": HotzConfig("paper", 160, 320),
    "tiny": HotzConfig("tiny", 32, 64),
}
PILOTNET_PRESETS: dict[str, PilotNetConfig] = {
    "paper": PilotNetConfig("paper", 66, 200),
}
# Every model's presets, by model name (a study adds a preset to the model's own dict).
PRESETS: dict[str, Mapping[str, ModelConfig]] = {
    "stlstm": STLSTM_PRESETS,
    "hotz": HOTZ_PRESETS,
    "pilotnet": PILOTNET_PRESETS,
}

DEFAULT_PRESET = {"stlstm": "edge", "hotz": "paper", "pilotnet": "paper"}


class UnknownModelError(UsageError):
    """An unknown model name or preset (as ``--model``/``--preset`` give it: a usage error,
    exit status 2; a checkpoint that names one is refused as bad input where it is read)."""


@dataclass(frozen=True)
class ModelSpec:
    """What a checkpoint and an exported model say about their model."""

    model: str
    preset: str
    height_px: int
    width_px: int
    clip_len: int


def model_config(model: str, preset: str | None = None) -> ModelConfig:
    """The preset's config dataclass; raises UnknownModelError naming the accepted values."""
    if model not in PRESETS:
        raise UnknownModelError(f"unknown model {model!r}; expected one of {sorted(PRESETS)}")
    preset = preset or DEFAULT_PRESET[model]
    if preset not in PRESETS[model]:
        raise UnknownModelError(
            f"unknown preset {preset!r} for model {model!r}; "
            f"expected one of {sorted(PRESETS[model])}"
        )
    return PRESETS[model][preset]


def model_spec(model: str, preset: str | None = None) -> ModelSpec:
    cfg = model_config(model, preset)
    return ModelSpec(model, cfg.preset, cfg.height_px, cfg.width_px, cfg.clip_len)


def build_model(model: str, preset: str | None = None) -> nn.Module:
    """A freshly initialised model for (model, preset); input (N, T, H, W, 3) uint8 RGB."""
    cfg = model_config(model, preset)
    if isinstance(cfg, STLSTMConfig):
        return STLSTM(cfg)
    if isinstance(cfg, HotzConfig):
        return HotzCNN(cfg)
    return PilotNet(cfg)


def build_stlstm(preset: str | None = None) -> STLSTM:
    """A freshly initialised ST-LSTM: ``build_model("stlstm", preset)``, typed as such."""
    net = build_model("stlstm", preset)
    assert isinstance(net, STLSTM)  # the "stlstm" presets are STLSTMConfigs
    return net
