"""The bus owner process is small: python-can, the DBC codec and the safety state machine.

What it imports is measured in a fresh interpreter running its module's import and the modules
it runs (the faulty test bus included), the way tests/runtime/test_runtime_no_torch.py checks
torch: no onnxruntime, OpenCV, MCAP, numpy, nor the loop, perception or the log writer."""

from __future__ import annotations

import subprocess
import sys

HEAVY = (
    "onnxruntime",
    "cv2",
    "mcap",
    "mcap_protobuf",
    "numpy",
    "torch",
    "h5py",
    "stlstm.runtime.loop",
    "stlstm.runtime.perception",
    "stlstm.runtime.log.writer",
    "stlstm.runtime.cli",
)


def test_the_bus_owner_process_imports_nothing_heavy():
    code = (
        "import sys\n"
        "import stlstm.runtime.owner.process, stlstm.runtime.hil.faultbus\n"
        "import can.interfaces.udp_multicast, can.interfaces.virtual\n"
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"the bus owner imported: {out.stdout.strip()}"
