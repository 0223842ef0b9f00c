"""``stlstm.runtime.hil.owner_faults`` with the tests' 20 Hz mean model (needs onnx: the dev
install): the bus owner's failure table.

    .venv/bin/python tools/owner_faults.py                # every fault
    .venv/bin/python tools/owner_faults.py freeze kill    # some
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stlstm.runtime.hil.owner_faults import PERIOD_MS, main
from tests.onnx_fixtures import write_mean_model

if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as tmp:
        model = write_mean_model(Path(tmp), stream=True, frame_rate_hz=1000.0 / PERIOD_MS)
        sys.exit(main(["--model", str(model), *sys.argv[1:]]))
