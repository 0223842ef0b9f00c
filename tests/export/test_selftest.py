"""The self-test references the exporter writes: the fp32 graph's outputs on the reference clips,
and the INT8 tolerance from the quantized graph's deviation on this CPU."""

from __future__ import annotations

import numpy as np
import pytest

from stlstm.export.metadata import with_changes
from stlstm.export.ortutil import make_session
from stlstm.export.selftest import INT8_TOL_MARGIN_DEG, SELFTEST_CLIPS, selftest_fields
from stlstm.runtime.selftest import FP32_TOL_DEG, reference_clips, reference_outputs
from tests.onnx_fixtures import expected_deg, tiny_contract, unrolled_model

CONTRACT = tiny_contract()


class OffsetSession:
    """A session whose output on clip ``k`` is ``offsets_deg[k]`` away from the real one's."""

    def __init__(self, session, offsets_deg):
        self._session, self._offsets, self._k = session, list(offsets_deg), 0

    def run(self, names, feeds):
        out = self._session.run(names, feeds)[0] + np.float32(self._offsets[self._k])
        self._k += 1
        return [out]


@pytest.fixture(scope="module")
def fp32():
    return make_session(unrolled_model(CONTRACT))


def test_the_references_are_the_fp32_graph_on_the_reference_clips(fp32):
    fields, quantized = selftest_fields(fp32, CONTRACT, seed=7, clips=3)
    assert quantized is None
    assert fields["selftest_seed"] == 7 and fields["selftest_clips"] == 3
    assert fields["selftest_tol_deg"] == FP32_TOL_DEG
    clips = reference_clips(7, 3, CONTRACT.clip_len, 16, 32)
    ref = [float(v) for v in str(fields["selftest_ref_deg"]).split(",")]
    assert ref == pytest.approx([expected_deg(c) for c in clips], abs=1e-4)


def test_the_runtime_reads_back_what_was_written(fp32):
    fields, _ = selftest_fields(fp32, CONTRACT)
    assert fields["selftest_clips"] == SELFTEST_CLIPS
    contract = with_changes(CONTRACT, **fields)  # as stlstm-export writes them
    clips = reference_clips(contract.selftest_seed, SELFTEST_CLIPS, 3, 16, 32)
    name, feed = CONTRACT.output_name, CONTRACT.input_name
    outputs = [fp32.run([name], {feed: c[None]})[0].item() for c in clips]
    assert reference_outputs(contract) == pytest.approx(outputs, abs=1e-6)


def test_the_int8_tolerance_is_twice_its_worst_deviation_plus_the_margin(fp32):
    offsets = [0.01, -0.2, 0.05, 0.0]
    fields, quantized = selftest_fields(fp32, CONTRACT, OffsetSession(fp32, offsets), clips=4)
    assert quantized is not None
    assert quantized["selftest_ref_deg"] == fields["selftest_ref_deg"]  # the fp32 references
    assert quantized["selftest_tol_deg"] == pytest.approx(2 * 0.2 + INT8_TOL_MARGIN_DEG, rel=1e-3)
    assert fields["selftest_tol_deg"] == FP32_TOL_DEG
