"""runtime/core/cpu.py: the instruction sets read from /proc/cpuinfo and the kernel's hwcaps."""

import platform

from stlstm.runtime.core.cpu import CpuInfo, parse_cpuinfo, read_cpu

EPYC = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 7B12
flags\t\t: fpu sse sse2 ssse3 sse4_1 sse4_2 avx avx2 fma bmi2
processor\t: 1
flags\t\t: fpu
"""
SAPPHIRE = (
    "model name\t: Intel(R) Xeon(R) Platinum 8481C\nflags\t: sse4_1 avx2 avx512f "
    "avx512bw avx512_vnni amx_tile amx_int8 avx_vnni\n"
)
NEOVERSE = "processor\t: 0\nFeatures\t: fp asimd evtstrm aes asimddp sve i8mm\nCPU part\t: 0xd40\n"


def test_avx2_without_vnni_saturates_and_says_so():
    cpu = parse_cpuinfo(EPYC, "x86_64")
    assert cpu.isa == ("sse4_1", "avx2") and cpu.model_name == "AMD EPYC 7B12"
    assert not cpu.u8s8_exact and not cpu.has_int32_dot and cpu.int8_kernel == "x86-avx2"
    assert "saturating" in cpu.describe() and cpu.to_metadata()["u8s8_exact"] == "false"


def test_vnni_and_amx_are_exact():
    cpu = parse_cpuinfo(SAPPHIRE, "x86_64")
    assert cpu.u8s8_exact and cpu.has_int32_dot and cpu.int8_kernel == "x86-amx"
    assert cpu.isa[-2:] == ("amx_tile", "amx_int8")
    assert parse_cpuinfo("flags: sse4_1 avx2 avx_vnni\n", "x86_64").int8_kernel == "x86-avx-vnni"
    # no AVX2 at all: the SSE kernels widen to int16 and sum in int32
    assert parse_cpuinfo("flags: sse2 sse4_1\n", "x86_64").u8s8_exact


def test_arm_features_line():
    cpu = parse_cpuinfo(NEOVERSE, "aarch64")
    assert cpu.isa == ("asimd", "asimddp", "i8mm", "sve") and cpu.int8_kernel == "arm-i8mm"
    assert cpu.u8s8_exact and cpu.has_int32_dot
    plain = CpuInfo("aarch64", "", frozenset({"asimd"}))
    assert plain.int8_kernel == "arm-neon" and plain.u8s8_exact and not plain.has_int32_dot


def test_this_machine_reports_its_own_instruction_sets(tmp_path):
    cpu = read_cpu()
    assert cpu.machine == platform.machine()
    if cpu.is_x86 or cpu.is_arm:
        assert cpu.isa, cpu.describe()  # every x86-64 has SSE4.1 here, every aarch64 asimd
    missing = read_cpu(str(tmp_path / "no-cpuinfo"))
    assert missing.machine == platform.machine()


def test_the_cpu_class_names_the_model_and_the_kernel_family():
    assert parse_cpuinfo(EPYC, "x86_64").cpu_class == "AMD EPYC 7B12 (x86-avx2)"
    assert parse_cpuinfo(SAPPHIRE, "x86_64").cpu_class.endswith("(x86-amx)")
    assert parse_cpuinfo(NEOVERSE, "aarch64").cpu_class == "aarch64 (arm-i8mm)"  # no model name
