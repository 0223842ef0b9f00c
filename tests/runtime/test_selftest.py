"""runtime/selftest.py: the start-up self-test on the shipped models, and its refusals."""

import hashlib
import shutil
from pathlib import Path

import can
import pytest

from stlstm.runtime.core.config import SessionConfig
from stlstm.runtime.core.contract import KEY_PREFIX
from stlstm.runtime.core.cpu import CpuInfo, read_cpu
from stlstm.runtime.model_file import load_model
from stlstm.runtime.selftest import (
    SelfTestError,
    check_int8_kernels,
    check_model,
    reference_clips,
    self_tested,
)

ASSETS = Path(__file__).resolve().parents[2] / "runtime" / "assets"
DIGEST = "f160350d71e866d1"  # the bytes of reference_clips(20240607, 2, 3, 8, 16), on x86-64
AVX2 = CpuInfo("x86_64", "AMD EPYC", frozenset({"sse4_1", "avx2"}))
VNNI = CpuInfo("x86_64", "Xeon", frozenset({"sse4_1", "avx2", "avx512bw", "avx512_vnni"}))


def test_reference_clips_are_the_same_bytes_everywhere():
    """Only uint32 arithmetic: this digest holds on x86 and aarch64 alike (the arm64 lane runs
    this test under emulation)."""
    x = reference_clips(20240607, 2, 3, 8, 16)
    assert x.shape == (2, 3, 8, 16, 3) and x.dtype.name == "uint8"
    assert hashlib.sha256(x.tobytes()).hexdigest()[:16] == DIGEST
    assert x.std() > 0 and (reference_clips(1, 2, 3, 8, 16) != x).mean() > 0.9


@pytest.mark.parametrize(
    "name,stream",
    [
        ("stlstm-edge-ch2.onnx", True),
        ("stlstm-edge-ch2.onnx", False),
        ("stlstm-edge-ch2.int8.onnx", True),
        ("stlstm-edge-ch2.int8.onnx", False),
        ("stlstm-edge.onnx", True),
        ("stlstm-edge.int8.onnx", False),
    ],
)
def test_shipped_models_pass_their_self_test_here(name, stream):
    model = load_model(ASSETS / name, SessionConfig(), stream=stream)
    assert model.contract.selftest_clips >= 4  # the shipped models carry their references
    lines: list[str] = []
    tested = self_tested(model, lines.append)
    rec = tested.metadata_record()
    assert float(rec["selftest.max_dev_deg"]) <= model.contract.selftest_tol_deg
    assert rec["selftest.cpu.isa"] == ",".join(read_cpu().isa)
    assert "largest deviation" in lines[0] and read_cpu().int8_kernel in lines[0]
    if model.contract.quantization.startswith("int8"):
        assert model.contract.int8_weight_bits == 7  # runs exactly on every CPU
    else:
        assert model.contract.selftest_tol_deg <= 1e-3


def _with_props(src: Path, dst_dir: Path, **fields: str) -> Path:
    """A copy of the model (and its split files) with contract fields appended (the last
    entry of a key wins, as tools/stamp_selftest.py relies on)."""
    from tools.stamp_graph_hash import metadata_entry

    for f in src.parent.glob(src.name.removesuffix(".onnx") + ".*"):
        shutil.copy(f, dst_dir / f.name)
    dst = dst_dir / src.name
    dst.write_bytes(
        dst.read_bytes() + b"".join(metadata_entry(KEY_PREFIX + k, v) for k, v in fields.items())
    )
    return dst


def test_a_model_that_does_not_reproduce_its_references_is_refused(tmp_path):
    src = ASSETS / "stlstm-edge-ch2.onnx"
    ref = load_model(src, SessionConfig(), stream=False).contract.selftest_ref_deg
    shifted = ",".join(f"{float(v) + 0.5!r}" for v in ref.split(","))
    bad = _with_props(src, tmp_path, selftest_ref_deg=shifted)
    with pytest.raises(SelfTestError, match=r"deviates 0\.5 deg .*\(tolerance 0\.001") as e:
        check_model(load_model(bad, SessionConfig()))
    assert read_cpu().int8_kernel in str(e.value) and e.value.exit_status == 1
    malformed = _with_props(src, tmp_path, selftest_ref_deg="1.0,x")
    with pytest.raises(SelfTestError, match="not a list of numbers"):
        check_model(load_model(malformed, SessionConfig(), stream=False))


def test_stlstm_run_refuses_it_in_one_line_before_the_bus(tmp_path, capsys):
    """In this process, so that python-can's virtual bus (in-process) would carry what
    stlstm-run sent: nothing, not even the inactive status."""
    from stlstm.runtime.cli import main

    src = ASSETS / "stlstm-edge-ch2.onnx"
    bad = _with_props(src, tmp_path, selftest_tol_deg="0", selftest_ref_deg="0,0,0,0")
    channel = f"selftest-{tmp_path.name}"
    with can.Bus(interface="virtual", channel=channel) as listener:
        rc = main(
            [
                "--model",
                str(bad),
                "--synthetic",
                "--max-frames",
                "5",
                "--fast",
                "--no-mcap",
                "--can-interface",
                "virtual",
                "--can-channel",
                channel,
            ]
        )
        assert listener.recv(timeout=0.2) is None
    assert rc == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "self-test failed" in err[0] and read_cpu().int8_kernel in err[0]
    with can.Bus(interface="virtual", channel=channel) as listener:  # the listener hears a run
        assert (
            main(
                [
                    "--model",
                    str(src),
                    "--synthetic",
                    "--max-frames",
                    "3",
                    "--fast",
                    "--no-mcap",
                    "--can-interface",
                    "virtual",
                    "--can-channel",
                    channel,
                ]
            )
            == 0
        )
        assert listener.recv(timeout=1.0) is not None
    assert "stlstm-run: self-test: 4 reference clips" in capsys.readouterr().err


def test_8bit_int8_weights_are_refused_where_the_kernels_saturate():
    int8 = load_model(ASSETS / "stlstm-edge-ch2.int8.onnx", SessionConfig(), stream=False)
    import dataclasses

    eight = dataclasses.replace(int8.contract, int8_weight_bits=8)
    with pytest.raises(SelfTestError, match=r"8-bit weights .* x86-avx2"):
        check_int8_kernels(eight, AVX2, "m.onnx")
    check_int8_kernels(eight, VNNI, "m.onnx")  # exact there
    check_int8_kernels(int8.contract, AVX2, "m.onnx")  # 7 bits: exact everywhere
    legacy = dataclasses.replace(int8.contract, int8_weight_bits=0)  # before the field: 8 bits
    with pytest.raises(SelfTestError):
        check_int8_kernels(legacy, AVX2, "m.onnx")
