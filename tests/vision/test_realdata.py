"""Real OAK-D clouds of boxes (tests/fixtures/realdata, MIT): imported, measured, never wrong and ok."""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Any

import pytest

from edge.vision.bench_real import REAL_TOLERANCE, REALDATA_DIR, bench_real
from edge.vision.box_reference import top_face_reference, world_points
from edge.vision.recordings.importer import ImportRequest, import_capture

MANIFEST = json.loads((REALDATA_DIR / "clouds.json").read_text())
REFERENCE = json.loads((REALDATA_DIR / "reference.json").read_text())["boxes"]


@lru_cache(maxsize=1)
def real() -> dict[str, Any]:
    return bench_real()


def rows() -> dict[str, dict[str, Any]]:
    return {r["name"]: r for r in real()["rows"]}


def test_the_licence_travels_with_the_clouds() -> None:
    assert "MIT License" in (REALDATA_DIR / "LICENSE").read_text()
    assert "19cafe25703754d1154d4f88f7b623692cdd6f09" in (REALDATA_DIR / "README.md").read_text()
    for c in MANIFEST["clouds"]:
        assert (REALDATA_DIR / c["cloud"]).stat().st_size < 2_000_000


@pytest.mark.parametrize("name", [c["name"] for c in MANIFEST["clouds"] if c["whole"]])
def test_every_whole_box_is_measured_within_tolerance_of_its_reference(name: str) -> None:
    r = rows()[name]["configured"]
    assert r["status"] == "ok", r
    dev = r["deviation"]
    assert abs(dev["length_pct"]) <= REAL_TOLERANCE["length_pct"], dev
    assert abs(dev["width_pct"]) <= REAL_TOLERANCE["width_pct"], dev
    assert abs(dev["height_mm"]) <= REAL_TOLERANCE["height_mm"], dev
    assert set(r["evidence"]) == {"length", "width", "height"}
    assert all(0.5 < s <= 8.0 for s in r["uncertainty_mm"].values())


def test_the_box_that_is_not_whole_is_never_published() -> None:
    for c in MANIFEST["clouds"]:
        if not c["whole"]:
            for config in ("configured", "default"):
                assert rows()[c["name"]][config]["status"] == "rejected"


def test_no_real_cloud_gives_a_wrong_ok_result_with_either_config() -> None:
    # The default config measures soft grain bags: one oblique view of a box cannot see its far sides,
    # so it rejects them as low_confidence rather than guessing a bulge.
    summary = real()
    assert summary["wrong_ok"] == 0
    assert summary["whole_measured"] == summary["whole"] == 4
    for r in summary["rows"]:
        if r["whole"] and r["default"]["status"] != "ok":
            assert r["default"]["reason"] == "low_confidence", r["name"]


def test_the_reference_is_reproducible(tmp_path: Path) -> None:
    for c in MANIFEST["clouds"]:
        floor = REALDATA_DIR / c["floor"] if c["floor"] else None
        cap = import_capture(
            ImportRequest([REALDATA_DIR / c["cloud"]], tmp_path / c["name"], floor=floor)
        ).capture
        ref = top_face_reference(world_points(cap)).as_json()
        for k in ("length_mm", "width_mm", "height_mm"):
            assert ref[k] == pytest.approx(REFERENCE[c["name"]][k], abs=0.5), (c["name"], k)


def test_the_cut_off_box_is_rejected_as_bag_partial() -> None:
    for c in MANIFEST["clouds"]:
        if not c["whole"]:
            for config in ("configured", "default"):
                assert rows()[c["name"]][config]["reason"] == "bag_partial", (c["name"], config)


def test_the_small_object_beside_the_cut_box_is_not_published_either(tmp_path: Path) -> None:
    # Placed under the object nearest the view's middle instead of the largest one in view, example_3
    # shows a whole object under the station's size limits: rejected, whatever the point count.
    from edge.config import config_from_dict, measure_settings
    from edge.vision.bench_real import real_station_config
    from edge.vision.pipeline import measure_capture

    cap = import_capture(
        ImportRequest([REALDATA_DIR / "example_3.ply"], tmp_path / "near", centre="nearest")
    ).capture
    assert "nearest" in cap.extra["imported"]["station_centre"]
    cfg = real_station_config()
    m = measure_capture(cap, measure_settings(cfg))
    assert (m.status, m.reason.slug) == ("rejected", "too_few_points")
    data = cfg.model_dump(mode="json")
    data["vision"]["min_bag_points"] = 100
    few = config_from_dict(data, source="test")
    m = measure_capture(cap, measure_settings(few))
    assert (m.status, m.reason.slug) == ("rejected", "size_out_of_limits")
