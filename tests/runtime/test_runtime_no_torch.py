"""The edge runtime never imports torch: every ``stlstm.runtime`` module (the edge loop, the data
readers, the bench, the HIL harness), in a fresh process. The static rules of the import graph
are in tests/test_import_graph.py; CI's edge install runs these tests with torch absent."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import stlstm.runtime


def runtime_modules() -> list[str]:
    """stlstm.runtime and every module and subpackage under it."""
    found = pkgutil.walk_packages(stlstm.runtime.__path__, prefix="stlstm.runtime.")
    return ["stlstm.runtime", *sorted(m.name for m in found)]


def test_importing_every_runtime_module_does_not_import_torch():
    modules = runtime_modules()
    assert {
        "stlstm.runtime.cli",
        "stlstm.runtime.loop",
        "stlstm.runtime.replay",
        "stlstm.runtime.data.comma",
        "stlstm.runtime.bench.cli",
        "stlstm.runtime.bench.torch_eager",
        "stlstm.runtime.hil.harness",
    } <= set(modules)
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    importlib.import_module(name)\n"
        "heavy = sorted(m for m in ('torch', 'onnx', 'stlstm.models', 'stlstm.export') "
        "if m in sys.modules)\n"
        "print(','.join(heavy))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"imported: {out.stdout.strip()}"


def test_importing_the_package_is_light():
    code = (
        "import sys, stlstm.runtime\n"
        "print(','.join(m for m in ('onnxruntime', 'cv2', 'can', 'mcap') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False
    )
    assert out.returncode == 0 and out.stdout.strip() == "", out.stdout + out.stderr
