"""`edge bench accuracy`'s tables for a terminal (the JSON is `edge.vision.bench.summarise`'s)."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.table import Table

from edge.vision.bench import PAPER, TARGET, format_accuracy


def print_accuracy(con: Console, summary: dict[str, Any], layout: tuple[float, ...]) -> None:
    """Every table and line `edge bench accuracy` prints without ``--json``."""
    _accuracy(con, summary, layout)
    _calibration(con, summary)
    _gate(con, summary)
    _verdict(con, summary)
    if summary.get("real"):
        _real(con, summary["real"])


def _accuracy(con: Console, summary: dict[str, Any], layout: tuple[float, ...]) -> None:
    table = Table(title=f"accuracy, angles {','.join(f'{a:g}' for a in layout)} (bags published ok)")
    for col in (
        "group",
        "dim",
        "n",
        "acc %",
        "RMSE mm",
        "max mm",
        "bias mm",
        "R²",
        "paper acc %",
        "paper RMSE",
    ):
        table.add_column(col)
    for row in format_accuracy(summary):
        table.add_row(*row)
    con.print(table)


def _calibration(con: Console, summary: dict[str, Any]) -> None:
    cal = Table(title="uncertainty: residuals within 1σ / 2σ (every bag measured; published ok)")
    for col in ("dim", "n", "within 1σ", "within 2σ", "median σ mm", "published: 1σ", "2σ"):
        cal.add_column(col)
    for d, c in summary["calibration"].items():
        p = summary["calibration_published"][d]
        if c.get("n"):
            cal.add_row(
                d, str(c["n"]), f"{100 * c['within_1_sigma']:.0f} %", f"{100 * c['within_2_sigma']:.0f} %",
                f"{c['median_sigma_mm']:.2f}",
                f"{100 * p['within_1_sigma']:.0f} %" if p.get("n") else "",
                f"{100 * p['within_2_sigma']:.0f} %" if p.get("n") else "",
            )  # fmt: skip
    con.print(cal)


def _gate(con: Console, summary: dict[str, Any]) -> None:
    gate = Table(title="[vision] max_uncertainty_mm: what each limit would publish from these bags")
    for col in ("limit mm", "published", "yield", "L RMSE / max mm", "W RMSE / max mm", "H RMSE / max mm"):
        gate.add_column(col)
    for g in summary["gate_sweep"]:
        gate.add_row(
            "none" if g["max_uncertainty_mm"] is None else f"{g['max_uncertainty_mm']:g}",
            str(g["published"]),
            f"{100 * g['yield']:.0f} %",
            *(
                f"{g[d]['rmse_mm']:.2f} / {g[d]['max_residual_mm']:.2f}" if g[d] else "-"
                for d in ("length", "width", "height")
            ),
        )
    con.print(gate)


def _verdict(con: Console, summary: dict[str, Any]) -> None:
    con.print(
        f"measurable {summary['measured_ok']}/{summary['measurable']} published ok "
        f"({100 * summary['yield']:.0f} %), {len(summary['low_confidence'])} rejected as low_confidence; "
        f"wrongly rejected: {summary['wrongly_rejected'] or 'none'}; cut-off rejected "
        f"{summary['cut_off_rejected']}/{summary['cut_off']}; "
        f"median {summary['median_ms_total']:.0f} ms per capture"
    )
    w1 = TARGET["within_1_sigma"]
    con.print(
        f"target per band: accuracy ≥ {TARGET['accuracy_pct']} %, "
        f"RMSE ≤ {TARGET['rmse_mm']['length']:g} mm, "
        f"max ≤ {'/'.join(f'{v:g}' for v in TARGET['max_residual_mm'].values())} mm; uncertainty "
        f"{100 * w1[0]:.0f}-{100 * w1[1]:.0f} % within 1σ, "
        f"≥ {100 * TARGET['within_2_sigma']:.0f} % within 2σ → "
        f"{'MET' if summary['meets_target'] else 'NOT MET'} "
        f"(bands {summary['bands_meet_target']}, calibration {summary['calibration_meets_target']}); "
        f"paper max residual {PAPER['max_residual_mm']}"
    )


def _real(con: Console, rs: dict[str, Any]) -> None:
    rt = Table(title=f"real clouds ({rs['root']}), configured {rs['station_config']}")
    for col in (
        "cloud",
        "whole",
        "status",
        "L mm (ref)",
        "W mm (ref)",
        "H mm (ref)",
        "dev L/W %, H mm",
        "±σ mm",
        "default config",
    ):
        rt.add_column(col)
    for r in rs["rows"]:
        c, ref = r["configured"], r["reference"]
        if c["status"] == "ok":
            cells = [f"{c[f'{d}_mm']:.1f} ({ref[f'{d}_mm']:.1f})" for d in ("length", "width", "height")]
            dev = c["deviation"]
            devs = f"{dev['length_pct']:+.1f} / {dev['width_pct']:+.1f}, {dev['height_mm']:+.1f}"
        else:
            cells = ["", "", ""]
            devs = f"{c['reason']}: {c.get('message', '')}"[:60]
        sig = "/".join(f"{v:.1f}" for v in c.get("uncertainty_mm", {}).values())
        default = r["default"]["status"] + (f" {r['default']['reason']}" if r["default"]["reason"] else "")
        rt.add_row(r["name"], "yes" if r["whole"] else "no", c["status"], *cells, devs, sig, default)
    con.print(rt)
    con.print(
        f"real clouds: {rs['whole_measured']}/{rs['whole']} whole boxes measured, "
        f"{rs['not_whole_rejected']}/{rs['not_whole']} cut rejected, "
        f"wrong ok results: {rs['wrong_ok']}"
    )
