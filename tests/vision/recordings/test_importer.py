"""`edge capture import` from point clouds and depth PNGs: placement, measurement, and every bad input."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from edge.config import StationConfig, measure_settings
from edge.errors import CaptureError
from edge.vision.capture import Capture, Intrinsics, read_capture
from edge.vision.pipeline import measure_capture
from edge.vision.pose import transform_points
from edge.vision.recordings import RecordingError, read_view
from edge.vision.recordings.base import ReadOptions, read_intrinsics_json
from edge.vision.recordings.cloud import estimate_intrinsics, project_to_depth
from edge.vision.recordings.importer import ImportRequest, import_capture, read_poses_json
from edge.vision.recordings.station_frame import depth_points, fit_floor, rail_angle_deg
from edge.vision.scene import ReferenceBox
from edge.vision.sim import reference_scene, simulate_capture

RIGID = StationConfig.model_validate({"vision": {"bag_shape": "rigid", "roi": "geometric"}})
BOX = ReferenceBox(300.0, 200.0, 120.0, yaw_deg=20.0, offset_x_mm=15.0, offset_y_mm=-10.0)


@lru_cache(maxsize=1)
def top_view() -> tuple[Capture, np.ndarray]:
    """A simulated top view of a rigid box and its camera-frame points (OpenCV axes)."""
    spec = replace(reference_scene(BOX, radius_m=0.75), angles_deg=(0.0,), angle_errors_deg=(0.0,))
    cap = simulate_capture(spec, np.random.default_rng(4))
    pts = depth_points(cap.frames[0].depth_m, cap.intrinsics)
    return cap, pts


def write_cloud(path: Path, pts_cv: np.ndarray, opengl: bool = True) -> Path:
    pts = pts_cv * np.array([1.0, -1.0, -1.0]) if opengl else pts_cv
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(np.full(pts.shape, 0.5))
    assert o3d.io.write_point_cloud(str(path), pcd)
    return path


def test_a_point_cloud_is_placed_by_its_floor_and_measures_the_box(tmp_path: Path) -> None:
    _, pts = top_view()
    src = write_cloud(tmp_path / "view.ply", pts)
    result = import_capture(ImportRequest([src], tmp_path / "cap"))
    back = read_capture(result.directory)
    assert len(back.frames) == 1 and back.frames[0].camera_to_world is not None
    assert back.frames[0].angle_deg == pytest.approx(0.0, abs=1.0)
    assert back.frames[0].color is not None  # the cloud's colours travel, for people
    assert result.provenance["pose"] == "from the floor: the view's own dominant plane"
    assert 0.0 < back.extra["depth_noise_mm_at_1m"] < 20.0  # read off the floor
    m = measure_capture(back, measure_settings(RIGID))
    assert m.status == "ok", m.message
    assert m.dims is not None
    assert m.dims.length_mm == pytest.approx(300.0, abs=6.0)
    assert m.dims.width_mm == pytest.approx(200.0, abs=6.0)
    assert m.dims.height_mm == pytest.approx(120.0, abs=3.0)


def test_a_thinned_cloud_gets_a_pinhole_at_its_own_point_spacing(tmp_path: Path) -> None:
    _, pts = top_view()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(0.015)
    thin = np.asarray(pcd.points)
    intr = estimate_intrinsics(thin)
    depth, _, used = project_to_depth(thin, intr)
    assert intr.fx < 384.0  # coarser than the camera's own pixels: the points' own spacing
    assert used > 0.85 * thin.shape[0]  # nearest per pixel: few points share a pixel
    assert 0.1 < float(np.count_nonzero(depth)) / depth.size < 0.9  # a sieve, as a thinned cloud is
    # Re-projected, the pixels land back on the points they came from (within half a pixel's ray).
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    back = np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], axis=1)
    tree = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(thin)))
    gaps = [np.sqrt(tree.search_knn_vector_3d(p, 1)[2][0]) for p in back[::50]]
    assert float(np.median(gaps)) < 0.5 * float(np.median(z)) / intr.fx + 1e-4


def test_pcd_with_opencv_axes_and_given_intrinsics(tmp_path: Path) -> None:
    cap, pts = top_view()
    src = write_cloud(tmp_path / "view.pcd", pts, opengl=False)
    (tmp_path / "intr.json").write_text(json.dumps(cap.intrinsics.as_dict()))
    intr, _ = read_intrinsics_json(tmp_path / "intr.json")
    view = read_view(src, ReadOptions(intrinsics=intr))
    assert view.intrinsics == cap.intrinsics
    assert "opencv axes" in view.notes[0]
    np.testing.assert_allclose(view.depth_m, cap.frames[0].depth_m, atol=1e-6)


def test_a_depth_png_with_intrinsics_and_rig_angles(tmp_path: Path) -> None:
    cap, _ = top_view()
    units = np.rint(cap.frames[0].depth_m / 0.0005).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), units)
    (tmp_path / "intr.json").write_text(json.dumps({**cap.intrinsics.as_dict(), "depth_scale": 0.0005}))
    intr, scale = read_intrinsics_json(tmp_path / "intr.json")
    req = ImportRequest(
        [tmp_path / "d.png"],
        tmp_path / "cap",
        ReadOptions(intrinsics=intr, depth_scale=scale),
        angles_deg=[0.0],
    )
    back = read_capture(import_capture(req).directory)
    assert back.frames[0].camera_to_world is None  # measured with the station's [rig]
    np.testing.assert_allclose(back.frames[0].depth_m, cap.frames[0].depth_m, atol=0.0003)


def test_several_views_with_given_poses(tmp_path: Path) -> None:
    spec = reference_scene(BOX, radius_m=0.75)
    cap = simulate_capture(spec, np.random.default_rng(5))
    sources = []
    for i, fr in enumerate(cap.frames):
        sources.append(write_cloud(tmp_path / f"v{i}.ply", depth_points(fr.depth_m, cap.intrinsics)))
    poses = [np.asarray(fr.camera_to_world).tolist() for fr in cap.frames]
    (tmp_path / "poses.json").write_text(json.dumps(poses))
    req = ImportRequest(
        sources,
        tmp_path / "cap",
        ReadOptions(intrinsics=cap.intrinsics),
        poses=read_poses_json(tmp_path / "poses.json"),
    )
    back = read_capture(import_capture(req).directory)
    assert [f.angle_deg for f in back.frames] == pytest.approx([-60.0, 0.0, 60.0], abs=0.01)
    m = measure_capture(back, measure_settings(RIGID))
    assert m.status == "ok" and m.dims is not None
    assert m.dims.length_mm == pytest.approx(300.0, abs=5.0) and m.dims.width_mm == pytest.approx(
        200.0, abs=5.0
    )


def test_the_floor_plane_and_rail_angle(tmp_path: Path) -> None:
    cap, pts = top_view()
    floor = fit_floor(pts)
    assert floor.d == pytest.approx(0.80, abs=0.01)  # the camera is R + axis height = 0.80 m above the belt
    assert abs(floor.normal[2]) > 0.99
    assert rail_angle_deg(cap.frames[0].camera_to_world) == pytest.approx(0.0, abs=1e-6)  # type: ignore[arg-type]


# --- bad input: each a RecordingError (a CaptureError) naming the file and the problem ----------------


def test_bad_recordings_are_named(tmp_path: Path) -> None:
    cases: list[tuple[Path, str]] = []
    (tmp_path / "x.xyz").write_text("1 2 3\n")
    cases.append((tmp_path / "x.xyz", "unknown recording type '.xyz'"))
    cases.append((tmp_path / "missing.ply", "recording not found"))
    (tmp_path / "text.ply").write_text("this is not a point cloud\n")
    cases.append((tmp_path / "text.ply", "no points (empty, corrupt, or not a PLY file)"))
    _, pts = top_view()
    write_cloud(tmp_path / "behind.ply", pts * np.array([1.0, 1.0, -1.0]), opengl=False)
    cases.append((tmp_path / "behind.ply", "of the points are not in front of the camera"))
    write_cloud(tmp_path / "few.ply", pts[:100])
    cases.append((tmp_path / "few.ply", "only 100 finite points (a view needs 500)"))
    for path, message in cases:
        with pytest.raises(RecordingError) as info:
            read_view(path, ReadOptions(axes="opencv"))
        assert str(path) in str(info.value) and message in str(info.value), info.value
        assert isinstance(info.value, CaptureError)


def test_bad_depth_pngs_are_named(tmp_path: Path) -> None:
    intr = Intrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)
    cv2.imwrite(str(tmp_path / "ok.png"), np.full((48, 64), 500, np.uint16))
    cv2.imwrite(str(tmp_path / "eight.png"), np.full((48, 64), 50, np.uint8))
    cv2.imwrite(str(tmp_path / "small.png"), np.full((40, 64), 500, np.uint16))
    cv2.imwrite(str(tmp_path / "zero.png"), np.zeros((48, 64), np.uint16))
    (tmp_path / "junk.png").write_bytes(b"\x89PNG not really")
    (tmp_path / "empty.png").write_bytes(b"")
    cases = [
        ("ok.png", None, "a depth PNG needs its camera's intrinsics (--intrinsics FILE.json)"),
        ("eight.png", intr, "depth must be 16-bit, got 8-bit"),
        ("small.png", intr, "depth is 64×40, intrinsics say 64×48"),
        ("zero.png", intr, "no pixel has depth"),
        ("junk.png", intr, "not a readable PNG"),
        ("empty.png", intr, "depth image is empty"),
    ]
    for name, given, message in cases:
        with pytest.raises(RecordingError, match=re.escape(message)) as info:
            read_view(tmp_path / name, ReadOptions(intrinsics=given))
        assert name in str(info.value)


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ("{", "invalid JSON at line 1"),
        ("[1, 2]", "intrinsics must be a JSON object"),
        ('{"width": 64, "height": 48, "fx": 40}', "intrinsics is missing fy, cx, cy"),
        ('{"width": 8, "height": 48, "fx": 40, "fy": 40, "cx": 1, "cy": 1}',
         "width must be an integer 16..4096"),
        ('{"width": 64, "height": 48, "fx": -1, "fy": 40, "cx": 1, "cy": 1}', "fx must be positive"),
        ('{"width": 64, "height": 48, "fx": 40, "fy": 40, "ppx": 1, "ppy": 1, "depth_scale": 0}',
         "depth_scale must be positive"),
    ],
)  # fmt: skip
def test_bad_intrinsics_files_are_named(tmp_path: Path, doc: str, message: str) -> None:
    (tmp_path / "i.json").write_text(doc)
    with pytest.raises(RecordingError, match=message) as info:
        read_intrinsics_json(tmp_path / "i.json")
    assert "i.json" in str(info.value)


def test_intrinsics_take_realsense_names_and_a_capture_manifest(tmp_path: Path) -> None:
    (tmp_path / "rs.json").write_text(
        '{"width": 64, "height": 48, "fx": 40, "fy": 41, "ppx": 31.5, "ppy": 23.5}'
    )
    assert read_intrinsics_json(tmp_path / "rs.json") == (Intrinsics(64, 48, 40.0, 41.0, 31.5, 23.5), None)
    with pytest.raises(RecordingError, match="intrinsics file not found"):
        read_intrinsics_json(tmp_path / "none.json")


def test_import_refuses_what_cannot_be_placed(tmp_path: Path) -> None:
    cap, pts = top_view()
    a = write_cloud(tmp_path / "a.ply", pts)
    b = write_cloud(tmp_path / "b.ply", pts[::2])
    with pytest.raises(RecordingError, match="several views need --pose"):
        import_capture(ImportRequest([a, a], tmp_path / "c1", ReadOptions(intrinsics=cap.intrinsics)))
    with pytest.raises(RecordingError, match=r"its intrinsics .* differ from"):
        import_capture(ImportRequest([a, b], tmp_path / "c2", angles_deg=[-60.0, 60.0]))
    with pytest.raises(RecordingError, match=r"2 rail angle\(s\) given for 1 view"):
        import_capture(ImportRequest([a], tmp_path / "c3", angles_deg=[0.0, 10.0]))
    with pytest.raises(RecordingError, match="two views have the same rail angle"):
        import_capture(
            ImportRequest(
                [a, a], tmp_path / "c4", ReadOptions(intrinsics=cap.intrinsics), angles_deg=[5.0, 5.0]
            )
        )
    with pytest.raises(RecordingError, match="nothing to import"):
        import_capture(ImportRequest([], tmp_path / "c5"))


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ("[[1, 0, 0], [0, 1, 0]]", "expected a 4×4 pose or a list of them"),
        ('"x"', "poses must be 4×4 arrays of numbers"),
        ("[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]",
         "pose 0: camera_to_world rotation part is not orthonormal"),
        ("not json", "not a JSON pose file"),
    ],
)  # fmt: skip
def test_bad_pose_files_are_named(tmp_path: Path, doc: str, message: str) -> None:
    (tmp_path / "p.json").write_text(doc)
    with pytest.raises(RecordingError, match=message) as info:
        read_poses_json(tmp_path / "p.json")
    assert "p.json" in str(info.value)


def test_a_view_with_no_floor_is_refused(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    blob = rng.normal(0.0, 0.3, (5000, 3)) + np.array([0.0, 0.0, 1.5])  # no dominant plane in it
    src = write_cloud(tmp_path / "blob.ply", blob, opengl=False)
    with pytest.raises(RecordingError, match="no floor plane") as info:
        import_capture(ImportRequest([src], tmp_path / "cap"))
    assert "blob.ply" in str(info.value)


def test_a_placed_view_puts_the_box_at_the_station_centre(tmp_path: Path) -> None:
    _, pts = top_view()
    back = read_capture(
        import_capture(ImportRequest([write_cloud(tmp_path / "v.ply", pts)], tmp_path / "c")).directory
    )
    fr = back.frames[0]
    assert fr.camera_to_world is not None
    world = transform_points(fr.camera_to_world, depth_points(fr.depth_m, back.intrinsics))
    top = world[world[:, 2] > 0.06]
    assert np.hypot(*np.median(top[:, :2], axis=0)) < 0.02  # the box's middle, not the optical axis
    assert abs(float(np.median(world[world[:, 2] < 0.02, 2]))) < 0.002  # the floor at z = 0


def _floor_with_two_objects() -> np.ndarray:
    """A camera 1.2 m above a floor (camera frame): a small block in the middle, a large one off to a side."""
    g = np.arange(-1.2, 1.2, 0.01)
    x, y = np.meshgrid(g, g)
    floor = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 1.2)])
    s = np.arange(-0.05, 0.05, 0.01)
    sx, sy = np.meshgrid(s, s)
    small = np.column_stack([sx.ravel(), sy.ravel(), np.full(sx.size, 1.2 - 0.08)])
    b = np.arange(-0.15, 0.15, 0.01)
    bx, by = np.meshgrid(b, b)
    large = np.column_stack([bx.ravel() + 0.8, by.ravel() + 0.6, np.full(bx.size, 1.2 - 0.2)])
    return np.vstack([floor, small, large])


def test_the_station_centre_goes_under_the_largest_object_or_the_nearest_one() -> None:
    from edge.vision.recordings.station_frame import FloorPlane, object_centre

    pts = _floor_with_two_objects()
    floor = FloorPlane(normal=(0.0, 0.0, -1.0), d=1.2, rms_m=0.002, inliers=pts.shape[0])
    aim = np.array([0.0, 0.0, 1.2])
    largest = object_centre(pts, floor, aim)
    nearest = object_centre(pts, floor, aim, pick="nearest")
    assert largest is not None and nearest is not None
    assert np.allclose(largest[:2], [0.795, 0.595], atol=0.02)  # a bigger object off the middle wins
    assert np.allclose(nearest[:2], [-0.005, -0.005], atol=0.02)
    assert largest[2] == pytest.approx(1.2) and nearest[2] == pytest.approx(1.2)  # on the floor
    near_only = object_centre(pts, floor, aim, search_radius_m=0.5)
    assert near_only is not None and np.allclose(near_only[:2], nearest[:2])  # the far one is out of reach
