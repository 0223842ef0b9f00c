"""The bench's report: the text table, the JSON file and the latency histogram (PNG).

The report is a plain dict (``stlstm.runtime.bench.cli.run_bench``; what every report and every
benched way holds is checked by tests/runtime/bench/test_bench.py). matplotlib (Agg) is imported
only inside ``write_plot``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any


def write_json(report: dict[str, Any], path: str | Path) -> None:
    """The report as indented JSON (non-finite numbers as null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {k: v for k, v in report.items() if k != "samples_for_plot"}
    path.write_text(json.dumps(_finite(body), indent=2, sort_keys=False) + "\n")


def _finite(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def write_plot(report: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """Histogram of frame -> CAN latency per way (torch eager: inference); {"path"|"error"}."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return {
            "path": None,
            "error": "matplotlib is not installed: no plot (pip install matplotlib)",
        }
    samples = report.get("samples_for_plot", {})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    values = [v for vs in samples.values() for v in vs if v > 0]
    if values:
        lo, hi = min(values), max(values)
        edges = _log_edges(lo, hi, 60)
        for name, vs in samples.items():
            label = f"{name} (inference)" if name == "torch_eager" else name
            ax.hist(vs, bins=edges, histtype="step", linewidth=1.4, label=label)
        ax.set_xscale("log")
    target = report.get("targets", {}).get("p99_ms")
    if target:
        ax.axvline(
            target, color="k", linestyle="--", linewidth=1, label=f"p99 target {target:g} ms"
        )
    m = report.get("model", {})
    ax.set_title(
        f"stlstm-bench: {m.get('model')}/{m.get('preset')}, frame -> CAN latency, "
        f"paced at {report.get('config', {}).get('rate_hz', 0):g} Hz"
    )
    ax.set_xlabel("latency (ms, log scale)")
    ax.set_ylabel("frames")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return {"path": str(path), "error": None}


def _log_edges(lo: float, hi: float, n: int) -> list[float]:
    lo, hi = lo * 0.95, hi * 1.05 if hi > lo else lo * 2
    step = (math.log10(hi) - math.log10(lo)) / n
    return [10 ** (math.log10(lo) + i * step) for i in range(n + 1)]


def _f(x: float | None, fmt: str = "{:.2f}") -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def _cpu_class(report: dict[str, Any]) -> str:
    return str(report["machine"].get("cpu_class", "?"))


def cpu_tag(report: dict[str, Any]) -> str:
    """The CPU class the figures hold for, as every figure line ends: " [AMD EPYC (x86-avx2)]"."""
    return f" [{_cpu_class(report)}]"


def format_report(report: dict[str, Any]) -> str:
    """The human summary: set-up, one row per way, targets, the bus owner's hop, profile and
    sweep highlights; every line with a figure ends with the CPU class (``cpu_tag``)."""
    lines = _header(report)
    lines += ["", _table(report), ""]
    lines += _stages(report)
    lines += _targets(report)
    lines += _owner(report)
    lines += _profile(report)
    lines += _sweep(report)
    plot = report.get("plot")
    if plot:
        lines.append(f"plot: {plot['path']}" if plot.get("path") else f"plot: {plot['error']}")
    return "\n".join(lines)


def _header(report: dict[str, Any]) -> list[str]:
    m, mach, cfg = report["model"], report["machine"], report["config"]
    peak = mach["peak"]
    one = _f(peak["gemm_gflops_1thread"], "{:.0f}")
    one_read = _f(peak["read_gb_s_1thread"], "{:.1f}")
    lines = [
        (
            f"model: {m['model']}/{m['preset']} {m['input_hw'][0]}x{m['input_hw'][1]}, "
            f"clip {m['clip_len']}, {m['path']}"
        )
    ]
    lines.append(
        f"machine: {mach['cpu_model']} [{','.join(mach.get('cpu_isa', []))}; INT8 "
        f"{mach.get('int8_kernel', '?')}], cores {','.join(map(str, mach['cores_used']))} "
        f"of {mach['cpus_online']}, onnxruntime {mach['onnxruntime']}, torch "
        f"{mach['torch'] or '-'}, load average {mach['loadavg_1_5_15'][0]:.1f} at the "
        f"start, {mach.get('loadavg_at_end', [math.nan])[0]:.1f} at the end"
    )
    lines.append(
        f"roofline: fp32 GEMM {peak['gemm_gflops']:.0f} GFLOP/s (all threads "
        f"{peak['gemm_gflops_all']:.0f}, 1 thread {one}), INT8 GEMM "
        f"{peak['int8_gops']:.0f} GOP/s (onnxruntime MatMulInteger; all threads "
        f"{peak['int8_gops_all']:.0f}, 1 thread {peak['int8_gops_1thread']:.0f}), "
        f"read {peak['read_gb_s']:.1f} "
        f"GB/s (GEMV over {peak['read_bytes'] / 2**20:.0f} MiB; all threads "
        f"{peak['read_gb_s_all']:.1f}, 1 thread {one_read}), copy "
        f"{peak['copy_gb_s']:.1f} GB/s" + cpu_tag(report)
    )
    lines.append(
        f"frames: {cfg['frames']} per pass (+{cfg['warmup_frames']} warm-up), paced at "
        f"{cfg['rate_hz']:g} Hz, MCAP on{'' if cfg['log_images'] else ' (no images)'}, "
        + (
            f"SCHED_FIFO {cfg['rt_priority']} for the loop's threads"
            if cfg.get("rt_priority") is not None
            else "the normal scheduler"
        )
    )
    for path, g in report["graphs"].items():
        lines.append(
            f"graph: {Path(path).name}: {g['flops'] / 1e6:.1f} MFLOP "
            f"({g['mac_flops'] / max(g['flops'], 1):.0%} in Conv/Gemm, "
            f"{g['integer_flops'] / max(g['flops'], 1):.0%} on the integer units), "
            f"weights {g['weight_bytes'] / 2**20:.2f} MiB"
        )
    for path, err in report.get("graph_errors", {}).items():
        lines.append(f"graph: {Path(path).name}: not counted ({err})")
    for name, w in report.get("ways", {}).items():
        st = w.get("selftest") or {}
        if st.get("clips", "0") != "0":
            lines.append(
                f"self-test: {name}: largest deviation {st['max_dev_deg']} deg over "
                f"{st['clips']} reference clips (tolerance {st['tol_deg']}) on "
                f"{st.get('cpu.int8_kernel', '?')} [{st.get('cpu.isa', '')}]"
            )
    return lines


_COLUMNS = (
    "way",
    "inf p50",
    "inf p99",
    "e2e p50",
    "p90",
    "p99",
    "max",
    "mean",
    "fps",
    "max Hz",
    "CPU",
    "RSS MB",
    "x torch",
    "roofline",
    "cpu class",
)


def _table(report: dict[str, Any]) -> str:
    rows = [list(_COLUMNS)]
    for name, w in report["ways"].items():
        if not w.get("available"):
            rows.append([name, f"(not run: {w.get('reason', '')})"])
            continue
        inf = w["stages"]["infer"]
        e2e = w.get("end_to_end")
        roof = (w.get("roofline") or {}).get("critical_path")
        e2e_cols = (
            [_f(e2e[k]) for k in ("p50_ms", "p90_ms", "p99_ms", "max_ms", "mean_ms")]
            if e2e
            else ["-"] * 5
        )
        rows.append(
            [
                name,
                _f(inf["p50_ms"]),
                _f(inf["p99_ms"]),
                *e2e_cols,
                _f(w.get("sustained_fps"), "{:.0f}"),
                _f((w.get("max_rate_hz") or {}).get("p99"), "{:.0f}"),
                _f((w.get("paced") or {}).get("cpu_use"), "{:.2f}"),
                _f(w.get("peak_rss_mb"), "{:.0f}"),
                _f((w.get("vs_torch") or {}).get("infer_p50_speedup"), "{:.1f}x"),
                _f(roof["fraction_of_roofline"], "{:.0%}") + f" {roof['bound_by'][:3]}"
                if roof
                else "-",
                _cpu_class(report),
            ]
        )
    widths = [
        max(len(r[i]) for r in rows if len(r) > 2 and i < len(r)) for i in range(len(_COLUMNS))
    ]
    out = []
    for r in rows:
        if len(r) == 2:
            out.append(f"{r[0]:<{widths[0]}}  {r[1]}")
        else:
            out.append(
                "  ".join(
                    c.ljust(widths[i]) if i in (0, len(r) - 1) else c.rjust(widths[i])
                    for i, c in enumerate(r)
                )
            )
    out.append(
        "(ms; inf = inference stage, e2e = frame handed over by the source -> CAN "
        "command sent, paced; fps = free-running with MCAP; max Hz = 1/p99 of the "
        "loop's busy time per frame; CPU = cores busy, paced; x torch = torch eager "
        "inference p50 / this p50; roofline = bound / inference p50, com|mem-bound)"
    )
    return "\n".join(out)


def _targets(report: dict[str, Any]) -> list[str]:
    t = report["targets"]
    lines = []
    for name, w in t["ways"].items():
        parts = []
        if t["p99_ms"] is not None:
            parts.append(
                f"p99 {w['p99_ms']:.2f} ms {'<=' if w['p99_ok'] else '>'} {t['p99_ms']:g} ms"
            )
        fps = report["ways"][name].get("sustained_fps") or 0.0
        parts.append(
            f"{fps:.0f} fps {'>=' if w['sustained_fps_ok'] else '<'} {t['sustained_fps']:g}"
        )
        dropped = report["ways"][name]["paced"]["dropped"]
        parts.append(f"{dropped} dropped at {t['paced_rate_hz']:g} Hz")
        if w.get("torch_speedup_ok") is not None:
            speedup = report["ways"][name]["vs_torch"]["infer_p50_speedup"]
            parts.append(
                f"x{speedup:.1f} torch {'>=' if w['torch_speedup_ok'] else '<'} "
                f"x{t['torch_speedup']:g}"
            )
        steal = report["ways"][name]["paced"].get("host_steal")
        if steal is not None:  # time the hypervisor gave to other machines, in every figure
            parts.append(f"host steal {steal:.1%} during the paced pass")
        lines.append(f"target {name}: " + ", ".join(parts) + cpu_tag(report))
    return lines


_STAGE_LABELS = (
    ("queue", "queue"),
    ("preprocess", "preprocess"),
    ("infer", "inference"),
    ("handoff", "hand-off"),
    ("envelope", "envelope"),
    ("can", "CAN send"),
    ("after_send", "after send (tail)"),
    ("log", "log"),
)


def _stages(report: dict[str, Any]) -> list[str]:
    """Each way's stages, p50 / p99 (ms), and frame -> CAN beyond the inference stage."""
    lines = []
    for name, w in report["ways"].items():
        stages, e2e = w.get("stages"), w.get("end_to_end")
        if not w.get("available") or not stages or not e2e:
            continue
        parts = [
            f"{label} {stages[k]['p50_ms']:.2f}/{stages[k]['p99_ms']:.2f}"
            for k, label in _STAGE_LABELS
            if k in stages
        ]
        beyond = e2e["p50_ms"] - stages["infer"]["p50_ms"]
        lines.append(
            f"stages {name} (p50/p99 ms): {', '.join(parts)}; frame->CAN beyond inference "
            f"p50 {beyond:.2f} ms" + cpu_tag(report)
        )
    return lines


def _owner(report: dict[str, Any]) -> list[str]:
    """The hop through the bus owner's process, for the way timed through it."""
    lines = []
    for name, w in report["ways"].items():
        hop = w.get("bus_owner")
        if not hop:
            continue
        h, rt, e2e, added = hop["hop_ms"], hop["round_trip"], hop["end_to_end"], hop["added_ms"]
        e2e_added, direct = hop["e2e_added_ms"], hop["direct_to_bus"]
        lines.append(
            f"bus owner {name} (a process, paced): hop decision->bus p50 {_f(h['p50'], '{:.3f}')}"
            f" p99 {_f(h['p99'], '{:.3f}')} ms, round trip decision->report p50 "
            f"{rt['p50_ms']:.3f} p99 {rt['p99_ms']:.3f} ms, added to frame->CAN p50 "
            f"{added['p50']:+.3f} ms (decision->bus {hop['to_bus']['p50_ms']:.3f} against the "
            f"direct send's {direct['p50_ms']:.3f} at the median; p99s {added['p99']:+.3f} ms "
            f"apart), frame->CAN p50 {e2e['p50_ms']:.2f} p99 {e2e['p99_ms']:.2f} ms "
            f"({e2e_added['p50']:+.2f} / {e2e_added['p99']:+.2f} ms against the direct pass), "
            f"{hop['pass']['dropped']} dropped" + cpu_tag(report)
        )
    return lines


def _profile(report: dict[str, Any]) -> list[str]:
    prof = report.get("ort_profile")
    if not prof:
        return []
    head = (
        "costliest operators (onnxruntime profile, mean per run; Conv/Gemm: FLOP rate, "
        "others: tensor bytes read + written per second):"
    )
    lines = ["", head]
    for way, parts in prof.items():
        for part, p in parts.items():
            top = ", ".join(
                f"{s['name']} x{s['calls_per_run']:.0f} "
                f"{s['mean_us_per_run'] / 1e3:.2f} ms ({s['share']:.0%}, "
                + (
                    f"{s['gflops']:.0f} GFLOP/s"
                    if s["category"] == "mac" and s["gflops"] is not None
                    else f"{s['gb_s']:.0f} GB/s"
                )
                + ")"
                for s in p["by_op_type"][:6]
            )
            cat = p["time_by_category_us"]
            total = max(p["node_us_per_run"], 1e-9)
            lines.append(
                f"  {way} {part}: {total / 1e3:.2f} ms in nodes: Conv/Gemm "
                f"{cat['mac'] / total:.0%} (at {_f(p['mac_gflops'], '{:.0f}')} GFLOP/s), "
                f"elementwise {cat['elementwise'] / total:.0%}, data movement "
                f"{cat['none'] / total:.0%}" + cpu_tag(report)
            )
            lines.append(f"    top: {top}")
            lines.append(f"    profile: {p['file']}")
    return lines


def _sweep(report: dict[str, Any]) -> list[str]:
    sweep = report.get("sweep")
    if not sweep:
        return []
    lines = ["", f"session options ({sweep['way']}; inference and frame -> CAN, paced):"]
    for r in sweep["rows"]:
        lines.append(
            f"  {r['variant']:<24} inf p50 {r['infer']['p50_ms']:.2f} p99 "
            f"{r['infer']['p99_ms']:.2f}  e2e p99 {r['end_to_end']['p99_ms']:.2f} ms"
            f"  CPU {_f(r['cpu_use_paced'])}  {_f(r['sustained_fps'], '{:.0f}')} fps"
            + cpu_tag(report)
        )
    return lines
