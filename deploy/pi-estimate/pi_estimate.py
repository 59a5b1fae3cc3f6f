"""Turn the measured aarch64 counts (instructions, modelled DRAM traffic) into Raspberry Pi 4B time
ranges per stage, beside the x86 medians, and print the markdown table of pi-estimate.md.

    python3 pi_estimate.py results/a64m_1t_counts.json

Every constant below is either published (with its source in pi-estimate.md) or derived from a
published figure and a count measured here; nothing in this file is a Pi measurement."""

import json
import sys

# x86 medians of `edge bench pipeline --json --runs 30` (2 x86 cores, the worker's one library
# thread), the new tree's four runs of the pairs of 2026-12-25 07:27–07:31 UTC (docs/benchmarks.md);
# the network's is the bench's own `median_ms_detect_network`.
X86_MS = {
    "validate": (5.73, 6.48),
    "roi": (0.36, 0.46),
    "detect": (5.4, 6.11),
    "deproject": (5.23, 5.99),
    "refine": (8.89, 10.17),
    "fuse": (0.5, 0.57),
    "plane": (3.11, 3.57),
    "segment": (4.27, 4.86),
    "dimensions": (12.21, 14.2),
    "total": (46.4, 53.14),
    "ort_run": (4.34, 4.86),  # median_ms_detect_network
}
PER_VIEW = ["validate", "roi", "detect", "deproject", "refine"]
FUSED = ["fuse", "plane", "segment", "dimensions"]

F_MAX = 1.8e9  # newer Pi 4B boards (BCM2711 C0); the first boards run 1.5 GHz
F_BASE = 1.5e9
DECODE = 3  # A72 fetches/decodes at most 3 instructions a cycle (ARM TRM): a hard ceiling
IPC_HI = 1.0  # optimistic end: ncnn's published Yolo-FastestV2 time on a 1.8 GHz Pi 4 (47.03 ms, 1 thread),
#                  scaled to this model's FLOPs (0.189/0.212), would run our ORT count (74.9 M) at IPC 0.99;
#                  the sysbench-derived IPC (below) is lower still
IPC_LO = 0.7  # sysbench-derived: 1477.83 ev/s (published Pi 4) x 867,882 insn/ev (counted) = 1.28 G/s,
#                  i.e. IPC 0.86 at 1.5 GHz or 0.71 at 1.8 GHz; the lower reading, at 1.5 GHz, for the pessimistic end
BW_HI = 5.56e9  # Pi 4 STREAM, best kernel (scale), one thread (sci-pi.org.uk)
BW_LO = 4.84e9  # Pi 4 STREAM triad


def est(insn: float, dram: float) -> dict:
    floor = max(insn / (DECODE * F_MAX), dram / BW_HI)
    low = max(insn / (IPC_HI * F_MAX), dram / BW_HI)  # fast core, compute and memory overlap fully
    high = insn / (IPC_LO * F_BASE) + dram / BW_LO  # slow core, no overlap
    return {"floor": 1e3 * floor, "low": 1e3 * low, "high": 1e3 * high}


def main() -> None:
    c = json.load(open(sys.argv[1]))
    st = c["stages"]
    rows = []
    for k in PER_VIEW + FUSED + ["ort_run"]:
        s = st[k]
        rows.append((k, s["insn"], s["dram_bytes"], est(s["insn"], s["dram_bytes"])))
    staged = [k for k in PER_VIEW + FUSED]
    other_insn = st["total"]["insn"] - sum(st[k]["insn"] for k in staged)
    other_dram = st["total"]["dram_bytes"] - sum(st[k]["dram_bytes"] for k in staged)
    rows.append(("(between stages)", other_insn, other_dram, est(other_insn, other_dram)))
    tot = {"floor": 0, "low": 0, "high": 0}
    for name, _, _, e in rows:
        if name != "ort_run":
            for k in tot:
                tot[k] += e[k]
    print(
        "| stage | runs | x86 ms (measured) | aarch64 instructions, M (counted) | DRAM MB (modelled) "
        "| Pi floor ms | Pi estimate ms (low–high) | Pi/x86 |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, insn, dram, e in rows:
        x = X86_MS.get(name)
        runs = {"detect": "top view only", "ort_run": "in detect"}.get(
            name, "per view ×3" if name in PER_VIEW else "per capture"
        )
        xs = "–" if x is None else (f"{x[0]:g}" if x[0] == x[1] else f"{x[0]:g}–{x[1]:g}")
        ratio = "–" if x is None else f"{e['low'] / x[1]:.1f}–{e['high'] / x[0]:.1f}×"
        print(
            f"| {name} | {runs} | {xs} | {insn / 1e6:.1f} | {dram / 1e6:.1f} | {e['floor']:.0f} "
            f"| {e['low']:.0f}–{e['high']:.0f} | {ratio} |"
        )
    x = X86_MS["total"]
    print(
        f"| **total** | per capture | {x[0]:g}–{x[1]:g} | {st['total']['insn'] / 1e6:.1f} "
        f"| {st['total']['dram_bytes'] / 1e6:.1f} | {tot['floor']:.0f} | **{tot['low']:.0f}–{tot['high']:.0f}** "
        f"| {tot['low'] / x[1]:.1f}–{tot['high'] / x[0]:.1f}× |"
    )
    # After the last view: the last view's per-view stages (view 3 of 3, no detector) + fused + between.
    last = c["views"][-1]
    li = sum(v for k, v in last.items() if k in PER_VIEW)
    ld = last["dram_bytes"]
    fi = sum(st[k]["insn"] for k in FUSED) + other_insn
    fd = sum(st[k]["dram_bytes"] for k in FUSED) + other_dram
    after = {
        k: est(li, ld)[k]
        + sum(est(st[s]["insn"], st[s]["dram_bytes"])[k] for s in FUSED)
        + est(other_insn, other_dram)[k]
        for k in ("floor", "low", "high")
    }
    print(
        f"\nafter the last view: last view {li / 1e6:.1f} M insn / {ld / 1e6:.1f} MB, fused+between "
        f"{fi / 1e6:.1f} M insn / {fd / 1e6:.1f} MB -> floor {after['floor']:.0f} ms, "
        f"estimate {after['low']:.0f}–{after['high']:.0f} ms"
    )
    # Multi-core: the instruction share of the libraries that use the worker's 3 threads.
    lib = st["total"]["by_library"]
    par = (lib.get("opencv", 0) + lib.get("openblas", 0)) / st["total"]["insn"]
    ort = lib.get("onnxruntime", 0) / st["total"]["insn"]
    for p, what in ((par, "OpenCV + OpenBLAS"), (par + ort, "OpenCV + OpenBLAS + ORT")):
        print(
            f"{what}: {100 * p:.1f} % of instructions; Amdahl bound with 3 threads: "
            f"x{1 / (1 - p + p / 3):.3f} (at most {100 * (1 - (1 - p + p / 3)):.1f} % off)"
        )


if __name__ == "__main__":
    main()
