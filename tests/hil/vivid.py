"""The kernel's vivid test camera, driven from the tests: find it, set its controls, unplug it.

vivid (drivers/media/test-drivers/vivid) is a real V4L2 driver: real ioctls, buffers, formats,
frame intervals and controls. tools/vcan_vm.py loads it as one webcam (``/dev/video0``, plus a
video output node) and tells the guest where the module file is (``STLSTM_VM_MODULES_DIR``,
its parameters in ``STLSTM_VM_VIVID_PARAMS``), so a test can unload and reload it; on a
machine of your own, ``sudo modprobe vivid`` does, and ``modprobe -r`` / ``modprobe`` reload it.

Its controls used here (``v4l2-ctl -d /dev/video0 -L`` lists them):
``Percentage of Dropped Buffers`` (100: the camera delivers nothing while streaming),
``Disconnect`` (a USB unplug: every ioctl fails with ENODEV until all handles are closed),
``Horizontal Movement`` (the test pattern moves, so the model's input changes),
``OSD Text Mode`` (2: no text over the pattern) and ``Timestamp Source`` (below).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import shutil
import subprocess
import time
from pathlib import Path

from stlstm.runtime.sources import v4l2

DROPPED = "Percentage of Dropped Buffers"
DISCONNECT = "Disconnect"
MOVEMENT = "Horizontal Movement"
MOVE_RIGHT = 5  # menu item "Move Right" (3: "No Movement")
NO_MOVEMENT = 3
OSD = "OSD Text Mode"
OSD_NONE = 2
# vivid stamps a buffer by default with its ideal end-of-frame time, which is up to a frame
# period *later* than when the buffer is handed out (a real camera's end of frame is past by
# then); the camera source would take such a time as unusable. Start of exposure (what
# uvcvideo stamps) is in the past when the buffer is handed out (measured in the VM: 2-110 ms).
TIMESTAMP_SOURCE = "Timestamp Source"
START_OF_EXPOSURE = 1
DEFAULTS = {DROPPED: 0, MOVEMENT: NO_MOVEMENT, OSD: 0, TIMESTAMP_SOURCE: START_OF_EXPOSURE}


def find_vivid(dev_dir: str | Path = "/dev") -> str | None:
    """The first vivid video capture node, or None."""
    for node in v4l2.video_nodes(dev_dir):
        try:
            with v4l2.V4l2Device(node) as dev:
                caps = dev.capabilities()
        except OSError:
            continue
        if caps.driver == "vivid" and caps.single_planar_capture:
            return str(node)
    return None


def set_controls(path: str, values: dict[str, int]) -> None:
    """Set controls by name through a handle closed at once (vivid reconnects after a
    Disconnect only when every handle is closed)."""
    with v4l2.V4l2Device(path) as dev:
        for name, value in values.items():
            dev.set_control(dev.control(name).id, value)


def press_disconnect(path: str) -> None:
    set_controls(path, {DISCONNECT: 1})


def _modules_dir() -> str | None:
    return os.environ.get("STLSTM_VM_MODULES_DIR")


def can_reload() -> str | None:
    """Why vivid cannot be unloaded and loaded again here, or None when it can."""
    if os.geteuid() != 0:
        return "unloading vivid needs root"
    modules = _modules_dir()
    if modules:
        if not Path(modules, "vivid.ko").is_file() or not shutil.which("busybox"):
            return f"no vivid.ko in {modules} or no busybox"
        return None
    if shutil.which("modprobe") is None:
        return "no modprobe"
    return None


def _run(argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(argv, check=False, capture_output=True, text=True, timeout=60)


def unload() -> bool:
    """One try at removing the vivid module; False while a handle keeps it in use.

    The ``delete_module`` system call itself (non-blocking, as rmmod makes it), not an rmmod
    process: :func:`unplug` must hit the moment the runtime has closed the camera and not yet
    reopened it, which is its reopen backoff (0.1 s) plus the reopen. Measured in the VM: the
    camera stayed closed 46 and 141 ms, and one ``busybox rmmod`` took over a second to start,
    so the module stayed in use through every Disconnect. Anything else (no such call, not
    permitted, not loaded) goes to ``busybox rmmod`` / ``modprobe -r`` as before."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        delete_module = libc.delete_module
    except (OSError, AttributeError):
        delete_module = None
    if delete_module is not None:
        delete_module.argtypes = [ctypes.c_char_p, ctypes.c_uint]
        if delete_module(b"vivid", os.O_NONBLOCK) == 0:
            return True
        if ctypes.get_errno() in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EBUSY):
            return False  # in use
    argv = ["busybox", "rmmod", "vivid"] if _modules_dir() else ["modprobe", "-r", "vivid"]
    return _run(argv).returncode == 0


def load() -> None:
    """Load vivid again (as the VM did) and wait for its capture node."""
    if _modules_dir():
        params = os.environ.get("STLSTM_VM_VIVID_PARAMS", "").split()
        done = _run(["busybox", "insmod", f"{_modules_dir()}/vivid.ko", *params])
    else:
        done = _run(["modprobe", "vivid"])
    if done.returncode != 0:
        raise RuntimeError(f"loading vivid failed: {done.stderr.strip()}")
    deadline = time.monotonic() + 30
    while find_vivid() is None:
        if time.monotonic() > deadline:
            raise RuntimeError("vivid loaded but no capture node appeared within 30 s")
        time.sleep(0.1)


def unplug(path: str, tries: int = 20, window_s: float = 1.0) -> tuple[int, int]:
    """Unplug the camera under whoever holds it: press Disconnect (the holder gets ENODEV and
    closes it), then unload the module before the holder opens it again (tried every 5 ms:
    :func:`unload` is one system call). Returns the tries it
    took and when (monotonic ns) the Disconnect that worked was pressed: the camera was gone
    from then on (an earlier try may have left it delivering); raises RuntimeError when the
    module stayed in use."""
    pressed_ns = time.monotonic_ns()
    for attempt in range(1, tries + 1):
        if find_vivid() is not None:
            pressed_ns = time.monotonic_ns()
            with contextlib.suppress(OSError):  # already disconnected
                press_disconnect(path)
        deadline = time.monotonic() + window_s
        while time.monotonic() < deadline:
            if unload():
                return attempt, pressed_ns
            time.sleep(0.005)
    raise RuntimeError(f"vivid stayed in use through {tries} disconnects")
