"""The CPU's instruction sets, as far as onnxruntime's integer kernels care.

``read_cpu()`` reads them from the CPU itself: the ``flags`` line of ``/proc/cpuinfo`` on x86,
the kernel's hardware capabilities (``getauxval(AT_HWCAP)``, which qemu-user emulates too) on
aarch64. ``CpuInfo.u8s8_exact`` says whether onnxruntime's u8 x s8 kernels (``MatMulInteger``,
``QGemm``, ``QLinearConv`` with int8 weights) compute the exact integer product here:

- x86 with AVX-512 VNNI, AVX-VNNI or AMX: ``vpdpbusd`` / ``tdpbusd`` add u8 x s8 products into
  int32: exact.
- x86 with AVX2 (or AVX-512BW) but no VNNI: ``vpmaddubsw`` adds each PAIR of u8 x s8 products
  into int16 with saturation: 255 x 127 x 2 = 64,770 > 32,767, so full-range int8 weights can
  saturate. Weights within +-64 (7 bits) cannot (255 x 64 x 2 = 32,640): exact again.
- x86 without AVX2 (SSE4.1 kernels widen to int16 and use ``pmaddwd``): exact.
- aarch64 (``sdot``/``udot`` with asimddp, ``smmla`` with i8mm, else widening NEON): exact.

Plain data, numpy-free: ``python -m stlstm.runtime.core.cpu`` prints it.
"""

from __future__ import annotations

import ctypes
import platform
from dataclasses import dataclass

# The flags that decide which integer kernel runs (in the order they are reported).
X86_FLAGS = (
    "sse4_1",
    "avx2",
    "avx512f",
    "avx512bw",
    "avx512_vnni",
    "avx_vnni",
    "amx_tile",
    "amx_int8",
)
ARM_FLAGS = ("asimd", "asimddp", "i8mm", "sve", "sve2")
# Linux aarch64 hwcaps (arch/arm64/include/uapi/asm/hwcap.h).
_AT_HWCAP, _AT_HWCAP2 = 16, 26
_HWCAP = {"asimd": 1 << 1, "asimddp": 1 << 20, "sve": 1 << 22}
_HWCAP2 = {"sve2": 1 << 1, "i8mm": 1 << 13}
# The largest |int8 weight| whose u8 x s8 pair sum cannot saturate int16 (vpmaddubsw).
SAFE_WEIGHT_ABS_MAX = 64
INT16_MAX = 32767


@dataclass(frozen=True)
class CpuInfo:
    """What this CPU is and which of the instruction sets above it has."""

    machine: str  # platform.machine(): "x86_64", "aarch64", ...
    model_name: str
    flags: frozenset[str]

    @property
    def isa(self) -> tuple[str, ...]:
        """The relevant instruction sets present, in a fixed order."""
        known = X86_FLAGS if self.is_x86 else ARM_FLAGS if self.is_arm else ()
        return tuple(f for f in known if f in self.flags)

    @property
    def is_x86(self) -> bool:
        return self.machine.lower() in ("x86_64", "amd64", "i686", "i386")

    @property
    def is_arm(self) -> bool:
        return self.machine.lower() in ("aarch64", "arm64")

    @property
    def has_int32_dot(self) -> bool:
        """u8 x s8 dot products accumulate into int32 in hardware (VNNI, AMX, ARM dot product)."""
        if self.is_x86:
            return bool(self.flags & {"avx512_vnni", "avx_vnni", "amx_int8"})
        return self.is_arm and bool(self.flags & {"asimddp", "i8mm"})

    @property
    def u8s8_exact(self) -> bool:
        """onnxruntime's u8 x s8 kernels compute the exact product of full-range int8 weights."""
        if self.is_x86:
            saturating = bool(self.flags & {"avx2", "avx512bw"})
            return self.has_int32_dot or not saturating
        return self.is_arm

    @property
    def int8_kernel(self) -> str:
        """A short name of the u8 x s8 kernel family onnxruntime uses here."""
        f = self.flags
        if self.is_x86:
            for flag, name in (
                ("amx_int8", "x86-amx"),
                ("avx512_vnni", "x86-avx512-vnni"),
                ("avx_vnni", "x86-avx-vnni"),
                ("avx512bw", "x86-avx512bw"),
                ("avx2", "x86-avx2"),
            ):
                if flag in f:
                    return name
            return "x86-sse"
        if self.is_arm:
            return "arm-i8mm" if "i8mm" in f else "arm-dotprod" if "asimddp" in f else "arm-neon"
        return self.machine or "unknown"

    @property
    def cpu_class(self) -> str:
        """The class of CPU a latency figure holds for: its model and the kernel family
        onnxruntime picks on it, e.g. "AMD EPYC (x86-avx2)" (figures from one class do not
        carry to another: see docs/cpus.md)."""
        return f"{self.model_name or self.machine or 'unknown CPU'} ({self.int8_kernel})"

    def describe(self) -> str:
        """One line: the machine, the kernel family and the instruction sets."""
        isa = ",".join(self.isa) or "none of " + ",".join(X86_FLAGS if self.is_x86 else ARM_FLAGS)
        exact = "exact" if self.u8s8_exact else "saturating int16 pairs"
        return f"{self.machine} {self.int8_kernel} [{isa}] (u8xs8 {exact}; {self.model_name})"

    def to_metadata(self) -> dict[str, str]:
        return {
            "machine": self.machine,
            "model_name": self.model_name,
            "isa": ",".join(self.isa),
            "int8_kernel": self.int8_kernel,
            "u8s8_exact": str(self.u8s8_exact).lower(),
        }


def parse_cpuinfo(text: str, machine: str) -> CpuInfo:
    """A ``CpuInfo`` from ``/proc/cpuinfo``'s text (the first processor's flags / Features)."""
    flags: set[str] = set()
    model = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("flags", "features") and not flags:
            flags = set(value.split())
        elif key in ("model name", "cpu model", "hardware") and not model:
            model = value.strip()
    return CpuInfo(machine, model, frozenset(flags))


def _arm_hwcaps() -> set[str]:
    """aarch64 capabilities from the auxiliary vector (empty where getauxval is missing)."""
    try:
        libc = ctypes.CDLL(None)
        getauxval = libc.getauxval
    except (OSError, AttributeError):
        return set()
    getauxval.restype, getauxval.argtypes = ctypes.c_ulong, [ctypes.c_ulong]
    hw, hw2 = getauxval(_AT_HWCAP), getauxval(_AT_HWCAP2)
    return {k for k, bit in _HWCAP.items() if hw & bit} | {
        k for k, bit in _HWCAP2.items() if hw2 & bit
    }


def read_cpu(cpuinfo_path: str = "/proc/cpuinfo") -> CpuInfo:
    """This machine's ``CpuInfo``. On aarch64 the hwcaps win over ``/proc/cpuinfo`` (which
    qemu-user passes through from the host)."""
    machine = platform.machine()
    try:
        with open(cpuinfo_path, encoding="utf-8", errors="replace") as f:
            info = parse_cpuinfo(f.read(), machine)
    except OSError:
        info = CpuInfo(machine, "", frozenset())
    if info.is_arm:
        caps = _arm_hwcaps()
        if caps:
            model = info.model_name if "asimd" in info.flags else ""
            info = CpuInfo(machine, model, frozenset(caps))
    return info


if __name__ == "__main__":
    print(read_cpu().describe())
