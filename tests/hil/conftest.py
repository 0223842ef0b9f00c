"""Hardware-in-the-loop tests: they need a real SocketCAN ``vcan0``, else they are skipped.

Every test in this folder is marked ``hil`` and skipped, with a reason that says how to run
it, unless python-can can open ``vcan0`` with the ``socketcan`` interface and the interface
is up; with ``STLSTM_HIL_REQUIRED=1`` (as in CI) that is an error instead. Run them natively
(``sudo tools/vcan_setup.sh`` then ``pytest tests/hil``) or inside the qemu VM
(``python3 tools/vcan_vm.py -- .venv/bin/python -m pytest tests/hil``).

The autouse fixture of tests/conftest.py fails any test that leaves a python-can bus open
(python-can's own ``test/conftest.py`` habit): buses must be shut down, best with
``with can.Bus(...)``.

The camera tests (``test_camera_*.py``) need the kernel's vivid test camera
(``tests/hil/vivid.py``): tools/vcan_vm.py loads it; natively ``sudo modprobe vivid``. Without
it they are skipped, saying so; with ``STLSTM_HIL_REQUIRED=1`` that is an error.

The bench test runs the real exported ST-LSTM ``tiny`` model, built on the host (torch is far
too slow under the VM's emulation) by ``tools/make_hil_model.py`` into
``.hil/models/stlstm-tiny.onnx``; ``STLSTM_HIL_MODEL`` names another file (tools/ci_hil.sh
sets it). Without the file that test is skipped, saying how to build it; with
``STLSTM_HIL_REQUIRED=1`` it is an error.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

HIL_DIR = Path(__file__).resolve().parent
TESTS_DIR = HIL_DIR.parent
REPO_ROOT = TESTS_DIR.parent
if str(REPO_ROOT) not in sys.path:  # the tests package (tests.runtime_helpers, ...)
    sys.path.insert(0, str(REPO_ROOT))
from tests.hil import vivid  # noqa: E402  (needs REPO_ROOT on the path)
from tests.runtime_helpers import BusTracker  # noqa: E402  (needs REPO_ROOT on the path)

CHANNEL = "vcan0"

HOW_TO_RUN = (
    "natively: sudo tools/vcan_setup.sh && .venv/bin/python -m pytest tests/hil; "
    "or in the VM: python3 tools/vcan_vm.py -- .venv/bin/python -m pytest tests/hil"
)

# Inside tools/vcan_vm.py the CPU is emulated (TCG, roughly 200x slower than the host):
# timeouts there are generous. No test asserts a speed.
IN_VM = os.environ.get("STLSTM_VCAN_VM") == "1"
TIMEOUT_S = 120.0 if IN_VM else 15.0
REQUIRED = os.environ.get("STLSTM_HIL_REQUIRED") == "1"

HIL_MODEL_ENV = "STLSTM_HIL_MODEL"
DEFAULT_HIL_MODEL = REPO_ROOT / ".hil" / "models" / "stlstm-tiny.onnx"
BUILD_HIL_MODEL = ".venv/bin/python tools/make_hil_model.py"


@functools.lru_cache(maxsize=1)
def vcan_unavailable_reason() -> str | None:
    """Why a real SocketCAN vcan0 cannot be used here, or None when it can."""
    try:
        bus = can.Bus(interface="socketcan", channel=CHANNEL)
    except (OSError, can.CanError, ImportError) as exc:
        return f"no SocketCAN {CHANNEL} ({type(exc).__name__}: {exc})"
    bus.shutdown()
    flags = Path(f"/sys/class/net/{CHANNEL}/flags")
    if flags.is_file() and not int(flags.read_text(), 16) & 0x1:  # IFF_UP
        return f"{CHANNEL} exists but is down (sudo tools/vcan_setup.sh brings it up)"
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark this folder's tests ``hil``; skip them all when there is no usable vcan0."""
    mine = [item for item in items if HIL_DIR in Path(str(item.path)).resolve().parents]
    if not mine:
        return
    reason = vcan_unavailable_reason()
    if reason is not None and REQUIRED:
        raise pytest.UsageError(f"STLSTM_HIL_REQUIRED=1 but {reason}")
    for item in mine:
        item.add_marker(pytest.mark.hil)
        if reason is not None:
            item.add_marker(pytest.mark.skip(reason=f"{reason}; run them {HOW_TO_RUN}"))


def hil_model_path() -> tuple[Path, str]:
    """The HIL model file and where its name came from (the environment or the default)."""
    named = os.environ.get(HIL_MODEL_ENV)
    if named:
        return Path(named).resolve(), f"${HIL_MODEL_ENV}"
    return DEFAULT_HIL_MODEL, "the default path"


@pytest.fixture(scope="session")
def hil_model() -> Path:
    """The exported ST-LSTM tiny model (+ its streaming split) the bench runs.

    Missing: skipped, saying how to build it; an error with STLSTM_HIL_REQUIRED=1 (CI)."""
    path, source = hil_model_path()
    if not path.is_file():
        why = (
            f"no HIL model {path} ({source}); build it on the host first: {BUILD_HIL_MODEL}"
            f" (tools/ci_hil.sh does)"
        )
        if REQUIRED:
            pytest.fail(f"STLSTM_HIL_REQUIRED=1 but {why}", pytrace=False)
        pytest.skip(why)
    return path


@pytest.fixture
def vivid_camera() -> Iterator[str]:
    """The vivid capture node (``/dev/video0`` in the VM), its controls back at their
    defaults before and after the test; skipped (an error with STLSTM_HIL_REQUIRED=1)
    without one."""
    path = vivid.find_vivid()
    if path is None:
        why = (
            "no vivid camera (the kernel's V4L2 test driver): tools/vcan_vm.py loads it; "
            "natively: sudo modprobe vivid"
        )
        if REQUIRED:
            pytest.fail(f"STLSTM_HIL_REQUIRED=1 but {why}", pytrace=False)
        pytest.skip(why)
    vivid.set_controls(path, vivid.DEFAULTS)
    try:
        yield path
    finally:
        if vivid.find_vivid() is None:  # a test left it unloaded
            vivid.load()
        vivid.set_controls(vivid.find_vivid() or path, vivid.DEFAULTS)


@pytest.fixture
def bus_tracker_cls() -> type[BusTracker]:
    """The tracker class the leak check uses, for tests of the check itself."""
    return BusTracker


@pytest.fixture
def timeout_s() -> float:
    """A generous I/O timeout, longer inside the emulated VM."""
    return TIMEOUT_S


def _is_root() -> bool:
    return os.geteuid() == 0


def set_link(channel: str, state: str) -> None:
    """``ip link set dev CHANNEL up|down``; raises CalledProcessError with ip's message."""
    subprocess.run(
        ["ip", "link", "set", "dev", channel, state], check=True, capture_output=True, text=True
    )


@pytest.fixture
def link_control() -> Iterator[Callable[[str, str], None]]:
    """Bring vcan0 down and up during a test (needs root); vcan0 is up again afterwards."""
    if not _is_root():
        pytest.skip("bringing vcan0 down/up needs root (run the HIL tests as root or in the VM)")
    try:
        yield set_link
    finally:
        set_link(CHANNEL, "up")
