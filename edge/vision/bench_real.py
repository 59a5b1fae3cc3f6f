"""The real clouds' benchmark: real recordings imported, measured, and compared with a reference.

`edge bench accuracy` adds this table (docs/benchmarks.md, "Real clouds"): each cloud `clouds.json`
lists in ``tests/fixtures/realdata/luxonis-box-measurement`` is imported with `edge capture import`,
measured with the manifest's station config and with the default one, and compared with the box's
top-face reference (`edge.vision.box_reference`).  A wrong ok result fails it.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

from edge.config import StationConfig, config_from_dict, measure_settings
from edge.errors import EdgeError
from edge.results import ResultStatus
from edge.vision.box_reference import BoxReference, top_face_reference, world_points
from edge.vision.capture import Capture
from edge.vision.pipeline import measure_capture
from edge.vision.recordings.importer import ImportRequest, import_capture

REALDATA_DIR = (
    Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "realdata" / "luxonis-box-measurement"
)
REAL_TOLERANCE = {"length_pct": 5.0, "width_pct": 5.0, "height_mm": 10.0}


def _with_overrides(cfg: StationConfig, overrides: dict[str, Any]) -> StationConfig:
    data = cfg.model_dump(mode="json")
    for section, values in overrides.items():
        data.setdefault(section, {}).update(values)
    return config_from_dict(data, source="clouds.json station_config")


def _manifest(root: Path) -> dict[str, Any]:
    manifest_path = root / "clouds.json"
    try:
        manifest: dict[str, Any] = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise EdgeError(f"{manifest_path}: cannot read the real clouds' manifest ({exc})") from None
    return manifest


def real_station_config(root: Path = REALDATA_DIR, cfg: StationConfig | None = None) -> StationConfig:
    """``cfg`` (default: the defaults) with the overrides `clouds.json` gives for the real clouds."""
    return _with_overrides(cfg or StationConfig(), _manifest(root).get("station_config", {}))


def _measured(capture: Capture, conf: StationConfig, ref: BoxReference, whole: bool) -> dict[str, Any]:
    """One cloud measured with ``conf``: status, sizes against the reference, and whether it is a
    wrong ok (an ok for a box that is not whole, or outside `REAL_TOLERANCE`)."""
    m = measure_capture(capture, measure_settings(conf))
    out: dict[str, Any] = {
        "status": str(m.status),
        "reason": m.reason.slug if m.status is not ResultStatus.OK else "",
    }
    if m.status is ResultStatus.OK and m.dims is not None:
        d = m.dims
        dev = {
            "length_pct": 100.0 * (d.length_mm - ref.length_mm) / ref.length_mm,
            "width_pct": 100.0 * (d.width_mm - ref.width_mm) / ref.width_mm,
            "height_mm": d.height_mm - ref.height_mm,
        }
        within = all(abs(v) <= REAL_TOLERANCE[k] for k, v in dev.items())
        out.update(
            length_mm=round(d.length_mm, 1),
            width_mm=round(d.width_mm, 1),
            height_mm=round(d.height_mm, 1),
            deviation={k: round(v, 2) for k, v in dev.items()},
            within_tolerance=within,
            wrong_ok=(not whole) or not within,
        )
    else:
        out.update(message=m.message, wrong_ok=False)
    if m.dims is not None and m.dims.quality is not None:
        out.update(m.dims.quality.as_json())
    return out


def bench_real(root: Path = REALDATA_DIR, cfg: StationConfig | None = None) -> dict[str, Any]:
    """Import every real cloud `clouds.json` lists, measure it with the config there (on top of
    ``cfg``) and with ``cfg`` alone, and compare with the top-face reference (box_reference.py).

    A wrong ok result is an ok for a box that is not whole, or an ok outside `REAL_TOLERANCE`."""
    cfg = cfg or StationConfig()
    manifest = _manifest(root)
    station = _with_overrides(cfg, manifest.get("station_config", {}))
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for c in manifest["clouds"]:
            floor = root / c["floor"] if c.get("floor") else None
            imported = import_capture(ImportRequest([root / c["cloud"]], Path(tmp) / c["name"], floor=floor))
            ref = top_face_reference(world_points(imported.capture))
            row: dict[str, Any] = {"name": c["name"], "whole": bool(c["whole"]), "reference": ref.as_json()}
            for label, conf in (("configured", station), ("default", cfg)):
                row[label] = _measured(imported.capture, conf, ref, bool(c["whole"]))
            rows.append(row)
    whole = [r for r in rows if r["whole"]]
    return {
        "root": str(root),
        "station_config": manifest.get("station_config", {}),
        "tolerance": REAL_TOLERANCE,
        "rows": rows,
        "wrong_ok": sum(1 for r in rows for k in ("configured", "default") if r[k]["wrong_ok"]),
        "whole_measured": sum(1 for r in whole if r["configured"]["status"] == "ok"),
        "whole": len(whole),
        "not_whole_rejected": sum(1 for r in rows if not r["whole"] and r["configured"]["status"] != "ok"),
        "not_whole": len(rows) - len(whole),
    }
