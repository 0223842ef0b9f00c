"""The self-test references a model file carries (``runtime/selftest.py`` runs them on load).

``selftest_fields``: the reference clips (``runtime.selftest.reference_clips``, regenerated from
the seed), the fp32 graph's outputs on them, and the tolerance: ``FP32_TOL_DEG`` for the fp32
graph; for an INT8 graph twice its deviation from the fp32 outputs on this (the exporter's) CPU
plus ``INT8_TOL_MARGIN_DEG``, so a CPU whose integer kernels compute something else (saturate)
is refused while the exporter's own rounding passes.
"""

from __future__ import annotations

import numpy as np
import onnxruntime as ort

from ..runtime.core.contract import ModelContract
from ..runtime.selftest import FP32_TOL_DEG, reference_clips

SELFTEST_SEED = 20240607
SELFTEST_CLIPS = 4
INT8_TOL_MARGIN_DEG = 0.05


def session_outputs(
    session: ort.InferenceSession, contract: ModelContract, clips: np.ndarray
) -> np.ndarray:
    return np.array(
        [
            float(
                session.run([contract.output_name], {contract.input_name: c[None]})[0].reshape(-1)[
                    0
                ]
            )
            for c in clips
        ]
    )


def selftest_fields(
    fp32: ort.InferenceSession,
    contract: ModelContract,
    quantized: ort.InferenceSession | None = None,
    seed: int = SELFTEST_SEED,
    clips: int = SELFTEST_CLIPS,
) -> tuple[dict[str, object], dict[str, object] | None]:
    """(the fp32 file's selftest_* fields, the quantized file's or None), from the unrolled
    graphs' sessions and the fp32 contract (input size, clip length)."""
    x = reference_clips(
        seed, clips, contract.clip_len, contract.input_height_px, contract.input_width_px
    )
    ref = session_outputs(fp32, contract, x)
    text = ",".join(repr(float(np.float32(v))) for v in ref)
    base: dict[str, object] = {
        "selftest_seed": seed,
        "selftest_clips": clips,
        "selftest_ref_deg": text,
        "selftest_tol_deg": FP32_TOL_DEG,
    }
    if quantized is None:
        return base, None
    dev = float(np.max(np.abs(session_outputs(quantized, contract, x) - ref)))
    return base, {**base, "selftest_tol_deg": float(f"{2 * dev + INT8_TOL_MARGIN_DEG:.4g}")}
