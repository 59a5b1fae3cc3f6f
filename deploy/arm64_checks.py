"""What deploy/test-arm64.sh's steps printed, checked against what they should be.

Standard library only, so the arm64 root's /usr/bin/python3 runs it (no venv needed):

    python3 arm64_checks.py measure RESULTS.jsonl           the statuses and sizes of the captures
    python3 arm64_checks.py detect DETECT.json [GRAPH]      which detector graph ran (default plain)
    python3 arm64_checks.py run LOG BAGS                     `edge run --sim` journalled every bag
    python3 arm64_checks.py compare ARM64.jsonl X86.jsonl    the same captures measured on both
    python3 arm64_checks.py built VENV                       compiled packages pip built from source
    PYTHON arm64_checks.py renders DIR_A DIR_B              two renders of the same scenes, pixel by pixel
                                                            (needs numpy and cv2: a venv's python)

Each prints one line per thing checked and exits 1 if any is wrong (renders only reports).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

# What the station makes of the captures the script measures (tests/vision/test_cli.py renders the
# same bag; capture-320 is the committed fixture): the outcome, and for a rejection its reason.
EXPECTED = {
    "capture-320": ("ok", None),
    "bag-250x180x100": ("ok", None),
    "cut": ("rejected", "bag_partial"),
}
SIZE_TOLERANCE_MM = 8.0  # against truth.json, as tests/vision/test_cli.py holds the length
SAME_TOLERANCE_MM = 1.0  # arm64 against x86 on the same capture
DIMS = ("length_mm", "width_mm", "height_mm")


def _lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


def _reason(r: dict) -> str | None:
    return (r.get("reason") or {}).get("code")


def _sizes(r: dict) -> str:
    return " × ".join(f"{r[k]:.2f}" for k in DIMS) + " mm"


def measure(results: Path) -> int:
    bad = 0
    seen = set()
    for r in _lines(results):
        name = Path(r["capture"]).name
        seen.add(name)
        want_status, want_reason = EXPECTED.get(name, (None, None))
        reason = _reason(r)
        ms = r.get("timings_ms", {}).get("total")
        line = f"{name}: {r['status']}" + (f" {reason}" if reason else "")
        ok = r["status"] == want_status and reason == want_reason
        if r["status"] == "ok":
            truth = json.loads((Path(r["capture"]) / "truth.json").read_text())
            errs = [r[k] - truth[k] for k in DIMS]
            error = "/".join(f"{e:+.2f}" for e in errs)
            line += f", {_sizes(r)} (truth {_sizes(truth)}, error {error})"
            ok = ok and all(abs(e) < SIZE_TOLERANCE_MM for e in errs)
        if ms is not None:
            line += f", pipeline {ms:.0f} ms"
        if name not in EXPECTED:
            print(f"UNEXPECTED capture: {line}")
        elif not ok:
            print(f"WRONG (want {want_status} {want_reason or ''}): {line}")
        else:
            print(line)
        bad += not ok
    for name in sorted(set(EXPECTED) - seen):
        print(f"{name}: MISSING from {results}")
        bad += 1
    return 1 if bad else 0


def detect(doc_path: Path, want: str = "plain") -> int:
    doc = json.loads(doc_path.read_text())
    frames = [f for c in doc["captures"] for f in c.get("frames", [])]
    boxes = sum(len(f.get("detections", [])) for f in frames)
    model = Path(doc["model"]).name
    print(f"graph {doc['graph']} (want {want}), {model}, {boxes} boxes in {len(frames)} frames")
    return 0 if doc["graph"] == want and frames and boxes else 1


def run(log: Path, bags: int) -> int:
    text = log.read_text()
    m = re.search(r"journal: (\d+) ok, (\d+) rejected, (\d+) failed", text)
    if not m:
        print(f"no journal line in {log}")
        return 1
    ok, rejected, failed = map(int, m.groups())
    acc = re.search(r"mean accuracy \(ok bags\): ([^;]+);", text)
    print(f"journal: {ok} ok, {rejected} rejected, {failed} failed" + (f"; {acc.group(1)}" if acc else ""))
    return 0 if ok + rejected == bags and failed == 0 else 1


def compare(arm_path: Path, x86_path: Path) -> int:
    arm = {Path(r["capture"]).name: r for r in _lines(arm_path)}
    x86 = {Path(r["capture"]).name: r for r in _lines(x86_path)}
    bad = 0
    print(f"{'capture':17} {'arm64 (emulated)':32} {'x86_64':32} largest |Δ| mm  pipeline ms arm64 / x86")
    for name in sorted(set(arm) | set(x86)):
        a, x = arm.get(name), x86.get(name)
        if a is None or x is None:
            print(f"{name:17} missing on {'arm64' if a is None else 'x86_64'}")
            bad += 1
            continue

        def cell(r: dict) -> str:
            if r["status"] != "ok":
                return f"{r['status']} {_reason(r) or ''}"
            return f"ok {_sizes(r)}"

        diff = ""
        same = a["status"] == x["status"] and _reason(a) == _reason(x)
        if a["status"] == "ok" and x["status"] == "ok":
            worst = max(abs(a[k] - x[k]) for k in (*DIMS, "yaw_deg"))
            same = same and worst <= SAME_TOLERANCE_MM
            diff = f"{worst:.2f}"
        ms = "{:.0f} / {:.0f}".format(*(r.get("timings_ms", {}).get("total", float("nan")) for r in (a, x)))
        print(f"{name:17} {cell(a):32} {cell(x):32} {diff:12} {ms}{'' if same else '  DIFFERENT'}")
        bad += not same
    return 1 if bad else 0


def built(venv: Path) -> int:
    """Compiled packages in ``venv`` that pip built here from an sdist: their WHEEL tag is a bare
    ``linux_<arch>`` one, where PyPI's are ``manylinux``/``musllinux`` (pip's cache is not a witness:
    install.sh runs pip without one).  The project itself, pure Python, is not counted."""
    local = []
    for info in sorted(venv.glob("lib/python3*/site-packages/*.dist-info/WHEEL")):
        tags = [ln.split(":", 1)[1].strip() for ln in info.read_text().splitlines() if ln.startswith("Tag:")]
        if any(re.search(r"-linux_[a-z0-9_]+$", t) for t in tags):
            local.append(info.parent.name.removesuffix(".dist-info"))
    if not list(venv.glob("lib/python3*/site-packages")):
        print(f"built from source: no site-packages under {venv}")
        return 1
    print(
        "built from source: "
        + (", ".join(local) if local else "nothing (every compiled package is PyPI's wheel)")
    )
    return 1 if local else 0


def renders(a_dir: Path, b_dir: Path) -> int:
    """Depth images of the same captures, pixel by pixel (their PNG bytes may differ by zlib alone)."""
    import cv2
    import numpy as np

    for a_png in sorted(a_dir.glob("*/depth_*.png")):
        b_png = b_dir / a_png.relative_to(a_dir)
        if not b_png.is_file():
            continue
        a = cv2.imread(str(a_png), cv2.IMREAD_UNCHANGED).astype(np.int32)
        b = cv2.imread(str(b_png), cv2.IMREAD_UNCHANGED).astype(np.int32)
        d = np.abs(a - b)
        print(
            f"{a_png.parent.name}/{a_png.name}: {int((d > 0).sum())} of {d.size} pixels differ"
            + (f", by at most {int(d.max())} depth unit(s)" if d.any() else "")
        )
    return 0


def main(argv: list[str]) -> int:
    cmd, args = (argv[0], argv[1:]) if argv else ("", [])
    if cmd == "measure" and len(args) == 1:
        return measure(Path(args[0]))
    if cmd == "detect" and len(args) in (1, 2):
        return detect(Path(args[0]), *args[1:])
    if cmd == "run" and len(args) == 2:
        return run(Path(args[0]), int(args[1]))
    if cmd == "compare" and len(args) == 2:
        return compare(Path(args[0]), Path(args[1]))
    if cmd == "built" and len(args) == 1:
        return built(Path(args[0]))
    if cmd == "renders" and len(args) == 2:
        return renders(Path(args[0]), Path(args[1]))
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
