#!/usr/bin/env python3
"""Run one command inside a small qemu VM whose kernel has a real SocketCAN ``vcan0`` and a
real V4L2 camera (the kernel's ``vivid`` test driver as ``/dev/video0``).

For machines whose own kernel has no CAN support (``AF_CAN`` unsupported, no vcan module):
this boots a stock Debian kernel under qemu (TCG, ``-cpu Nehalem``) with a busybox initramfs,
loads the CAN modules (``can``, ``can-raw``, ``can-bcm``, ``can-dev``, ``vcan``) and ``vivid``
(one webcam: a capture node ``/dev/video0`` and an output node; its dependencies ``videodev``,
``videobuf2-*``, ``v4l2-tpg``, ``v4l2-dv-timings``, ``mc``, ``cec``, ``rc-core`` are resolved
from the modules' ``.modinfo`` like the CAN ones), shares the host's root filesystem over 9p,
brings ``vcan0`` up with ``tools/vcan_setup.sh``, chroots into the host's filesystem and runs
the command in the repository. The guest therefore runs the
host's own Python and virtual environment. The console is streamed to stdout; the exit status
of the command is read back from the shared filesystem and becomes this script's.

    python3 tools/vcan_vm.py [--build-dir DIR] [--timeout S] -- COMMAND...

Needs (Debian): ``apt-get install -y qemu-system-x86 busybox-static`` and a Debian kernel
image package in the build dir (``--fetch-kernel`` downloads it with ``apt-get download``).
The kernel and initramfs are built once and cached in the build dir (default ``<repo>/.hil``).

Exit status: the command's; 2 when something needed is missing or an argument is bad;
124 when the VM does not finish in time; 125 when the VM ended without running the command.
Inside the VM, ``/tmp`` is a private tmpfs (except when the checkout itself is under /tmp) and
``STLSTM_VCAN_VM=1`` is set (tests use it to allow for the emulated CPU, about 200x slower than
the host); ``STLSTM_VM_MODULES_DIR`` names the module files and ``STLSTM_VM_VIVID_PARAMS``
vivid's parameters, so a command can unload and
reload vivid (``busybox rmmod vivid``; ``busybox insmod DIR/vivid.ko PARAMS``).
``STLSTM_HIL_MODEL`` and
``STLSTM_HIL_REQUIRED`` (tests/hil) are passed on from the host's environment when set.

Standard library only: runs with any python3 >= 3.10.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import hashlib
import io
import json
import lzma
import os
import re
import shlex
import shutil
import stat
import struct
import subprocess
import sys
import tarfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

PROG = "vcan_vm"
REPO_ROOT = Path(__file__).resolve().parent.parent
IMAGE_FORMAT = "4"  # bump when the initramfs layout or /init changes

QEMU = "qemu-system-x86_64"
APT_QEMU = "apt-get install -y qemu-system-x86"
APT_BUSYBOX = "apt-get install -y busybox-static"
KERNEL_META_PACKAGE = "linux-image-amd64"
KERNEL_DEB_GLOB = "linux-image-*.deb"

# Modules the guest needs; their dependencies are read from each module's .modinfo.
ROOT_MODULES = ("virtio_pci", "9pnet_virtio", "9p", "can_raw", "can_bcm", "vcan", "vivid")
# Module parameters. vivid (the kernel's virtual video test driver) as one webcam: a video
# capture node (/dev/video0) and a video output node (/dev/video1, not a camera), one input of
# type webcam (discrete sizes and frame intervals, like a USB camera).
MODULE_PARAMS = {"vivid": "n_devs=1 node_types=0x101 num_inputs=1 input_types=0x0"}
# Where the guest command finds the initramfs's module files (to unload and reload vivid).
GUEST_MODULES_DIR = "/dev/stlstm-vm/modules"

EXIT_BAD_INPUT = 2
EXIT_TIMEOUT = 124
EXIT_VM_FAILED = 125

READY_MARKER = "@@stlstm-vm-ready@@"
POWER_DOWN = re.compile(r"^\[\s*\d+\.\d+\] reboot: Power down$")  # the last kernel line
GUEST_MOUNT = "/mnt"
PASSED_ENV = (
    "CI",
    "PYTEST_ADDOPTS",
    "PYTHONHASHSEED",
    "PYTHONDONTWRITEBYTECODE",
    "LANG",
    "STLSTM_HIL_MODEL",
    "STLSTM_HIL_REQUIRED",
)


class VmError(Exception):
    """Something the VM needs is missing or broken; the message says what and how to fix it."""

    def __init__(self, message: str, exit_code: int = EXIT_BAD_INPUT) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclass(frozen=True)
class VmConfig:
    """How to build and boot the VM."""

    build_dir: Path
    timeout_s: float = 900.0
    memory_mib: int = 4096
    cpus: int = 2
    kernel_deb: Path | None = None
    cwd: Path = REPO_ROOT
    env: dict[str, str] = field(default_factory=dict)
    keep_job: bool = False


@dataclass(frozen=True)
class VmImage:
    """A built kernel + initramfs pair."""

    kernel: Path
    initrd: Path
    kernel_release: str


@dataclass(frozen=True)
class VmResult:
    """What one run of the VM gave."""

    exit_code: int
    boot_s: float | None  # qemu start -> guest ready to run the command (vcan0 up)
    total_s: float


# ---------------------------------------------------------------- prerequisites


def find_qemu() -> str:
    """Path of qemu-system-x86_64; raises VmError naming the apt command when absent."""
    path = shutil.which(QEMU)
    if path is None:
        raise VmError(f"{QEMU} not found on PATH; install it with: {APT_QEMU}")
    return path


def _elf_is_static(data: bytes) -> bool:
    """True when an ELF64 executable has no program interpreter (PT_INTERP)."""
    if data[:4] != b"\x7fELF" or data[4] != 2:
        return False
    phoff = struct.unpack_from("<Q", data, 0x20)[0]
    phentsize, phnum = struct.unpack_from("<HH", data, 0x36)
    for i in range(phnum):
        (p_type,) = struct.unpack_from("<I", data, phoff + i * phentsize)
        if p_type == 3:  # PT_INTERP
            return False
    return True


def find_busybox() -> bytes:
    """The bytes of a statically linked busybox; raises VmError when there is none."""
    candidates = ["/bin/busybox", "/usr/bin/busybox", shutil.which("busybox") or ""]
    for candidate in candidates:
        if candidate and os.path.isfile(candidate):
            data = Path(candidate).read_bytes()
            if _elf_is_static(data):
                return data
            raise VmError(
                f"{candidate} is dynamically linked; install the static one: {APT_BUSYBOX}"
            )
    raise VmError(f"no busybox found (/bin/busybox); install it with: {APT_BUSYBOX}")


def kernel_fetch_hint(build_dir: Path) -> str:
    """The shell command that downloads the Debian kernel package into build_dir."""
    return (
        f"apt-get update && cd {shlex.quote(str(build_dir))} && apt-get download "
        f"$(apt-cache depends {KERNEL_META_PACKAGE} | sed -n 's/.*Depends: //p' | head -n1)"
    )


def find_kernel_deb(build_dir: Path, explicit: Path | None) -> Path:
    """The kernel .deb to use: the explicit one, else the newest linux-image-*.deb in build_dir."""
    if explicit is not None:
        if not explicit.is_file():
            raise VmError(f"--kernel-deb {explicit}: no such file")
        return explicit
    debs = sorted(build_dir.glob(KERNEL_DEB_GLOB), key=lambda p: p.stat().st_mtime)
    if not debs:
        raise VmError(
            f"no Debian kernel package ({KERNEL_DEB_GLOB}) in {build_dir}; get one with "
            f"--fetch-kernel, or: {kernel_fetch_hint(build_dir)}"
        )
    return debs[-1]


def fetch_kernel(build_dir: Path) -> Path:
    """Download the Debian kernel image package into build_dir with apt (needs its lists)."""
    if shutil.which("apt-get") is None or shutil.which("apt-cache") is None:
        raise VmError("--fetch-kernel needs apt-get and apt-cache (a Debian or Ubuntu host)")
    deps = subprocess.run(
        ["apt-cache", "depends", KERNEL_META_PACKAGE], check=False, capture_output=True, text=True
    )
    match = re.search(r"Depends:\s*(linux-image-\S+)", deps.stdout)
    if deps.returncode != 0 or match is None:
        raise VmError(
            f"apt-cache does not know {KERNEL_META_PACKAGE} (run apt-get update first): "
            f"{deps.stderr.strip() or deps.stdout.strip()}"
        )
    build_dir.mkdir(parents=True, exist_ok=True)
    got = subprocess.run(
        ["apt-get", "download", match.group(1)],
        check=False,
        cwd=build_dir,
        capture_output=True,
        text=True,
    )
    if got.returncode != 0:
        raise VmError(f"apt-get download {match.group(1)} failed: {got.stderr.strip()}")
    return find_kernel_deb(build_dir, None)


# ---------------------------------------------------------------- kernel package


def _deb_data_member(deb: io.BufferedReader, deb_path: Path) -> None:
    """Position an open .deb (an ar archive) at the start of its data.tar.* member."""
    if deb.read(8) != b"!<arch>\n":
        raise VmError(f"{deb_path}: not a Debian package (no ar header)")
    while True:
        header = deb.read(60)
        if len(header) < 60:
            raise VmError(f"{deb_path}: no data.tar member")
        name = header[:16].decode("ascii", "replace").strip().rstrip("/")
        size = int(header[48:58])
        if name.startswith("data.tar"):
            return
        deb.seek(size + (size & 1), os.SEEK_CUR)


def _member_bytes(tar: tarfile.TarFile, member: tarfile.TarInfo) -> bytes:
    """The contents of a regular-file member of ``tar``."""
    f = tar.extractfile(member)
    if f is None:
        raise OSError(f"{member.name}: not a regular file in the package")
    return f.read()


def _decompress_module(name: str, data: bytes) -> bytes:
    if name.endswith(".ko"):
        return data
    if name.endswith(".ko.xz"):
        return lzma.decompress(data)
    if name.endswith(".ko.gz"):
        return gzip.decompress(data)
    raise VmError(f"kernel module {name}: unsupported compression (need .ko, .ko.xz or .ko.gz)")


def module_name(path: str) -> str:
    """Kernel module name of a module file path (``net/can/can-raw.ko.xz`` -> ``can_raw``)."""
    base = path.rsplit("/", 1)[-1]
    return base.split(".ko", 1)[0].replace("-", "_")


def modinfo_depends(ko: bytes) -> list[str]:
    """The ``depends=`` list of an (uncompressed) ELF64 kernel module's .modinfo section."""
    shoff = struct.unpack_from("<Q", ko, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", ko, 0x3A)

    def section(i: int) -> tuple[int, int, int]:
        base = shoff + i * shentsize
        name_off = struct.unpack_from("<I", ko, base)[0]
        offset, size = struct.unpack_from("<QQ", ko, base + 0x18)
        return name_off, offset, size

    _, str_off, _ = section(shstrndx)
    for i in range(shnum):
        name_off, offset, size = section(i)
        end = ko.index(b"\0", str_off + name_off)
        if ko[str_off + name_off : end] == b".modinfo":
            for entry in ko[offset : offset + size].split(b"\0"):
                if entry.startswith(b"depends="):
                    deps = entry[len(b"depends=") :].decode()
                    return [d.replace("-", "_") for d in deps.split(",") if d]
            return []
    return []


def read_kernel_package(deb_path: Path, wanted: tuple[str, ...]) -> tuple[bytes, str, list]:
    """Kernel image, release and the modules ``wanted`` needs, in load order, from a .deb.

    Returns (vmlinuz bytes, kernel release, [(module file name, bytes), ...]). One streaming
    pass over the package keeps every module's dependency list and the bytes of the modules
    in the CAN, 9p and virtio directories; a second pass fetches any other dependency.
    """
    keep_dirs = (
        "/net/can/",
        "/net/9p/",
        "/fs/9p/",
        "/fs/netfs/",
        "/fs/fscache/",
        "/drivers/virtio/",
        "/drivers/net/can/",
    )
    depends: dict[str, list[str]] = {}
    paths: dict[str, str] = {}
    blobs: dict[str, bytes] = {}
    kernel: bytes | None = None
    release = ""

    def scan(fetch: set[str] | None) -> None:
        nonlocal kernel, release
        with open(deb_path, "rb") as deb:
            _deb_data_member(deb, deb_path)
            with tarfile.open(fileobj=deb, mode="r|*") as tar:
                for member in tar:
                    if not member.isfile():
                        continue
                    name = member.name
                    if fetch is None and re.search(r"/boot/vmlinuz-[^/]+$", name):
                        kernel = _member_bytes(tar, member)
                        release = name.rsplit("vmlinuz-", 1)[1]
                    elif "/kernel/" in name and ".ko" in name.rsplit("/", 1)[-1]:
                        mod = module_name(name)
                        if fetch is not None and mod not in fetch:
                            continue
                        data = _decompress_module(name, _member_bytes(tar, member))
                        paths[mod] = name
                        if fetch is None:
                            depends[mod] = modinfo_depends(data)
                        if fetch is not None or any(d in name for d in keep_dirs):
                            blobs[mod] = data

    scan(None)
    if kernel is None:
        raise VmError(f"{deb_path}: no boot/vmlinuz-* in the package (not a kernel image?)")
    order: list[str] = []

    def visit(mod: str, chain: tuple[str, ...]) -> None:
        if mod in order:
            return
        if mod not in depends:
            raise VmError(f"{deb_path}: module {mod} (needed by {' <- '.join(chain)}) not found")
        for dep in depends[mod]:
            visit(dep, (*chain, mod))
        order.append(mod)

    for root in wanted:
        visit(root, ("vm",))
    missing = {m for m in order if m not in blobs}
    if missing:
        scan(missing)
    modules = [(paths[m].rsplit("/", 1)[-1].split(".ko", 1)[0] + ".ko", blobs[m]) for m in order]
    return kernel, release, modules


# ---------------------------------------------------------------- initramfs


def cpio_newc(entries: list[tuple[str, int, bytes]]) -> bytes:
    """A cpio archive in the kernel's ``newc`` format from (path, mode, data) entries.

    For a symlink (``stat.S_IFLNK`` mode) the data is the link target.
    """
    out = io.BytesIO()

    def pad4() -> None:
        out.write(b"\0" * (-out.tell() % 4))

    for ino, (path, mode, data) in enumerate([*entries, ("TRAILER!!!", 0, b"")], start=1):
        name = path.encode() + b"\0"
        nlink = 2 if stat.S_ISDIR(mode) else 1
        fields = (ino, mode, 0, 0, nlink, 0, len(data), 0, 0, 0, 0, len(name), 0)
        out.write(b"070701" + b"".join(b"%08X" % f for f in fields))
        out.write(name)
        pad4()
        out.write(data)
        pad4()
    return out.getvalue()


INIT_SCRIPT = r"""#!/bin/busybox sh
# /init of the stlstm vcan VM, written by tools/vcan_vm.py. Loads the CAN and 9p modules,
# mounts the host's root over 9p, runs the job script it names in the kernel command line
# (stlstm_job=DIR) chrooted there, writes its exit status to DIR/status and powers off.
/bin/busybox mkdir -p /bin /sbin /usr/bin /usr/sbin /proc /sys /dev /mnt
/bin/busybox --install -s
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
fail() { echo "vcan-vm: $*"; poweroff -f; }
while read -r m args; do
    insmod "/modules/$m" $args || fail "insmod $m $args failed"
done < /modules/order
JOB=
for word in $(cat /proc/cmdline); do
    case "$word" in stlstm_job=*) JOB="${word#stlstm_job=}" ;; esac
done
[ -n "$JOB" ] || fail "no stlstm_job= on the kernel command line"
M=@MOUNT@
mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000 hostroot $M \
    || fail "cannot mount the host's root over 9p"
mount -t proc proc $M/proc
mount -t sysfs sys $M/sys
mount -t devtmpfs dev $M/dev
mkdir -p $M/dev/shm $M/dev/pts
mount -t tmpfs shm $M/dev/shm
mount -t devpts devpts $M/dev/pts
# The module files, for a guest command that unloads and reloads one (vivid), guest-only.
mkdir -p $M@MODULES@
mount --bind /modules $M@MODULES@
# A private /tmp, unless the job (so the checkout) lives under the host's /tmp.
case "$JOB" in /tmp|/tmp/*) ;; *) mount -t tmpfs tmp $M/tmp ;; esac
ip link set lo up
[ -f "$M$JOB/job.sh" ] || fail "no job script $JOB/job.sh on the shared filesystem"
echo "@READY@"
chroot $M /bin/sh "$JOB/job.sh"
echo $? > "$M$JOB/status"
sync
poweroff -f
"""


def build_initramfs(busybox: bytes, modules: list[tuple[str, bytes]]) -> bytes:
    """The gzipped initramfs: busybox, the modules (with their load order) and /init."""
    init = (
        INIT_SCRIPT.replace("@MOUNT@", GUEST_MOUNT)
        .replace("@READY@", READY_MARKER)
        .replace("@MODULES@", GUEST_MODULES_DIR)
    )
    dir_mode, exe_mode, file_mode = stat.S_IFDIR | 0o755, stat.S_IFREG | 0o755, stat.S_IFREG | 0o644
    entries: list[tuple[str, int, bytes]] = [
        ("bin", dir_mode, b""),
        ("bin/busybox", exe_mode, busybox),
        ("bin/sh", stat.S_IFLNK | 0o777, b"busybox"),
        ("dev", dir_mode, b""),
        ("modules", dir_mode, b""),
        (
            "modules/order",
            file_mode,
            "".join(
                f"{n} {MODULE_PARAMS.get(module_name(n), '')}".rstrip() + "\n" for n, _ in modules
            ).encode(),
        ),
    ]
    entries += [(f"modules/{name}", file_mode, data) for name, data in modules]
    entries.append(("init", exe_mode, init.encode()))
    return gzip.compress(cpio_newc(entries), compresslevel=6)


def build_image(config: VmConfig, log: bool = True) -> VmImage:
    """Kernel + initramfs for the VM, built into build_dir/vm unless already there.

    Raises VmError when busybox or the kernel package is missing or unusable.
    """
    deb = find_kernel_deb(config.build_dir, config.kernel_deb)
    busybox = find_busybox()
    stamp = {
        "format": IMAGE_FORMAT,
        "deb": deb.name,
        "deb_size": deb.stat().st_size,
        "busybox_sha256": hashlib.sha256(busybox).hexdigest(),
        "init_sha256": hashlib.sha256(INIT_SCRIPT.encode()).hexdigest(),
        "modules": list(ROOT_MODULES),
        "module_params": MODULE_PARAMS,
    }
    out = config.build_dir / "vm"
    stamp_path, kernel_path, initrd_path = out / "stamp.json", out / "vmlinuz", out / "initrd.gz"
    if stamp_path.is_file() and kernel_path.is_file() and initrd_path.is_file():
        old = json.loads(stamp_path.read_text())
        if {k: v for k, v in old.items() if k != "kernel_release"} == stamp:
            return VmImage(kernel_path, initrd_path, old["kernel_release"])
    if log:
        _note(f"building the VM image from {deb.name} (once; cached in {out})")
    kernel, release, modules = read_kernel_package(deb, ROOT_MODULES)
    out.mkdir(parents=True, exist_ok=True)
    kernel_path.write_bytes(kernel)
    initrd_path.write_bytes(build_initramfs(busybox, modules))
    stamp_path.write_text(json.dumps({**stamp, "kernel_release": release}, indent=1))
    return VmImage(kernel_path, initrd_path, release)


# ---------------------------------------------------------------- the job


def guest_environment(config: VmConfig) -> dict[str, str]:
    """Environment of the command inside the VM: sane PATH and HOME, the repo's venv first."""
    venv_bin = REPO_ROOT / ".venv" / "bin"
    path = ["/usr/local/sbin", "/usr/local/bin", "/usr/sbin", "/usr/bin", "/sbin", "/bin"]
    if venv_bin.is_dir():
        path.insert(0, str(venv_bin))
    env = {
        "PATH": ":".join(path),
        "HOME": os.environ.get("HOME", "/root"),
        "LANG": "C.UTF-8",
        "TERM": "dumb",
        "COLUMNS": "100",
        "STLSTM_VCAN_VM": "1",
        "STLSTM_VM_MODULES_DIR": GUEST_MODULES_DIR,
        "STLSTM_VM_VIVID_PARAMS": MODULE_PARAMS["vivid"],
    }
    if venv_bin.is_dir():
        env["VIRTUAL_ENV"] = str(venv_bin.parent)
    env.update({k: os.environ[k] for k in PASSED_ENV if k in os.environ})
    env.update(config.env)
    return env


def write_job(job_dir: Path, command: list[str], config: VmConfig) -> None:
    """The job script the guest runs in the chroot: environment, vcan0 up, then the command."""
    setup = REPO_ROOT / "tools" / "vcan_setup.sh"
    lines = [
        "#!/bin/sh",
        "# Written by tools/vcan_vm.py; run inside the VM, chrooted into the host's root.",
    ]
    lines += [f"export {k}={shlex.quote(v)}" for k, v in guest_environment(config).items()]
    lines += [
        f"cd {shlex.quote(str(REPO_ROOT))} || exit 1",
        f"/bin/sh {shlex.quote(str(setup))} -q vcan0 || exit 1",
        f"cd {shlex.quote(str(config.cwd))} || exit 1",
        f": > {shlex.quote(str(job_dir / 'started'))}",
        f"exec {shlex.join(command)} < /dev/null",
    ]
    job_dir.mkdir(parents=True)
    (job_dir / "job.sh").write_text("\n".join(lines) + "\n")


# ---------------------------------------------------------------- boot


def qemu_command(qemu: str, image: VmImage, job_dir: Path, config: VmConfig) -> list[str]:
    """The qemu command line: TCG (KVM hangs on the machines this is for), Nehalem CPU."""
    model = "passthrough" if os.geteuid() == 0 else "none"
    virtfs = f"local,path=/,mount_tag=hostroot,security_model={model},id=hostroot,multidevs=remap"
    append = f"console=ttyS0 quiet panic=-1 stlstm_job={job_dir}"
    groups = [
        ["-accel", "tcg", "-cpu", "Nehalem"],
        ["-m", f"{config.memory_mib}M", "-smp", str(config.cpus)],
        ["-nodefaults", "-display", "none", "-no-reboot", "-net", "none"],
        ["-chardev", "stdio,id=console,signal=off", "-serial", "chardev:console"],
        ["-kernel", str(image.kernel), "-initrd", str(image.initrd), "-append", append],
        ["-virtfs", virtfs],
    ]
    return [qemu] + [arg for group in groups for arg in group]


class _ConsolePump(threading.Thread):
    """Copies the guest console to stdout (CRLF -> LF), spots the ready marker, keeps a tail."""

    def __init__(self, stream, t0: float) -> None:
        super().__init__(daemon=True)
        self.stream = stream
        self.t0 = t0
        self.ready_s: float | None = None
        self.tail: deque[str] = deque(maxlen=20)

    def run(self) -> None:
        out = sys.stdout.buffer
        for raw in iter(self.stream.readline, b""):
            line = raw.replace(b"\r\n", b"\n").replace(b"\r", b"")
            text = line.decode("utf-8", "replace").rstrip("\n")
            if text.strip() == READY_MARKER:
                self.ready_s = time.monotonic() - self.t0
                _note(f"guest booted in {self.ready_s:.1f} s")
                continue
            if POWER_DOWN.search(text):
                continue
            self.tail.append(text)
            out.write(line)
            out.flush()


def run_in_vm(command: list[str], config: VmConfig) -> VmResult:
    """Boot the VM, run ``command`` in it, stream the console, return its exit status.

    Raises VmError for missing prerequisites (exit 2), a timeout (124) or a VM that ended
    without running the command (125).
    """
    qemu = find_qemu()
    if not config.cwd.is_dir():
        raise VmError(f"--cwd {config.cwd}: no such directory")
    if re.search(r"[\s\"'\\]", str(config.build_dir)):  # it goes on the kernel command line
        raise VmError(f"--build-dir {config.build_dir}: needs a path without blanks or quotes")
    image = build_image(config)
    job_dir = config.build_dir / "jobs" / f"{os.getpid()}-{time.time_ns()}"
    write_job(job_dir, command, config)
    try:
        return _boot(qemu_command(qemu, image, job_dir, config), job_dir, config.timeout_s)
    finally:
        if not config.keep_job:
            shutil.rmtree(job_dir, ignore_errors=True)


def _boot(qemu_argv: list[str], job_dir: Path, timeout_s: float) -> VmResult:
    t0 = time.monotonic()
    proc = subprocess.Popen(
        qemu_argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )
    pump = _ConsolePump(proc.stdout, t0)
    pump.start()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise VmError(
            f"the VM did not finish within {timeout_s:.0f} s (raise --timeout)", EXIT_TIMEOUT
        ) from None
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        pump.join(timeout=5)
    total_s = time.monotonic() - t0
    return VmResult(_job_status(job_dir, proc.returncode, pump), pump.ready_s, total_s)


def _job_status(job_dir: Path, qemu_rc: int, pump: _ConsolePump) -> int:
    status = job_dir / "status"
    if not status.is_file():
        last = next((t for t in reversed(pump.tail) if t.strip()), "(no console output)")
        raise VmError(
            f"the VM ended (qemu exit {qemu_rc}) without the command's exit status "
            f"(a kernel panic or an /init failure); last console line: {last}",
            EXIT_VM_FAILED,
        )
    if not (job_dir / "started").is_file():
        raise VmError(
            "the job stopped before the command: setting up vcan0 or the working "
            "directory failed inside the VM (see the console above)",
            EXIT_VM_FAILED,
        )
    return int(status.read_text().strip() or EXIT_VM_FAILED)


# ---------------------------------------------------------------- CLI


def _note(message: str) -> None:
    print(f"{PROG}: {message}", file=sys.stderr, flush=True)


def parse_args(argv: list[str] | None) -> tuple[VmConfig, list[str], bool]:
    parser = argparse.ArgumentParser(
        prog="vcan_vm.py",
        description="Run COMMAND in the repository inside a qemu VM with a real SocketCAN vcan0.",
        epilog="example: python3 tools/vcan_vm.py -- .venv/bin/python -m pytest tests/hil -q",
    )
    parser.add_argument(
        "--build-dir",
        type=Path,
        default=REPO_ROOT / ".hil",
        help="cache of the kernel package and the VM image (default: <repo>/.hil)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=900.0,
        metavar="S",
        help="kill the VM after S seconds (default 900)",
    )
    parser.add_argument("--memory-mib", type=int, default=4096, help="guest memory (default 4096)")
    parser.add_argument("--cpus", type=int, default=2, help="guest CPUs (default 2)")
    parser.add_argument(
        "--kernel-deb",
        type=Path,
        default=None,
        help="a Debian linux-image-*.deb (default: the newest one in the build dir)",
    )
    parser.add_argument(
        "--fetch-kernel",
        action="store_true",
        help="download the kernel package into the build dir with apt-get first",
    )
    parser.add_argument(
        "--cwd",
        type=Path,
        default=REPO_ROOT,
        help="working directory of COMMAND (default: the repository root)",
    )
    parser.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="extra environment variable for COMMAND (repeatable)",
    )
    parser.add_argument(
        "--build-only", action="store_true", help="build (or check) the VM image and exit"
    )
    parser.add_argument(
        "--keep-job",
        action="store_true",
        help="keep the job directory (job.sh, status) under BUILD_DIR/jobs",
    )
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND [ARGS...]")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command and not args.build_only:
        parser.error("no COMMAND given (put it after --)")
    env = {}
    for item in args.env:
        name, sep, value = item.partition("=")
        if not sep or not name:
            parser.error(f"--env {item!r}: expected NAME=VALUE")
        env[name] = value
    config = VmConfig(
        build_dir=args.build_dir.resolve(),
        timeout_s=args.timeout,
        memory_mib=args.memory_mib,
        cpus=args.cpus,
        kernel_deb=args.kernel_deb,
        cwd=args.cwd.resolve(),
        env=env,
        keep_job=args.keep_job,
    )
    if args.fetch_kernel:
        config = dataclasses.replace(config, kernel_deb=fetch_kernel(config.build_dir))
    return config, command, args.build_only


def main(argv: list[str] | None = None) -> int:
    try:
        config, command, build_only = parse_args(argv)
        if build_only:
            image = build_image(config)
            _note(f"VM image ready: {image.kernel} ({image.kernel_release}), {image.initrd}")
            return 0
        result = run_in_vm(command, config)
    except VmError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    boot = f"{result.boot_s:.1f} s" if result.boot_s is not None else "?"
    _note(f"command exited {result.exit_code}; boot {boot}, total {result.total_s:.1f} s")
    return result.exit_code


if __name__ == "__main__":
    sys.exit(main())
