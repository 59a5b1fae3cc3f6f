"""A PNG a person checks at a glance: each view with its ROI, and the fused top view with the result."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.errors import EdgeError
from edge.results import BagResult, ResultStatus
from edge.vision.capture import Capture
from edge.vision.config import RigSection
from edge.vision.frames import RoiStage
from edge.vision.measurement import Measurement
from edge.vision.pipeline import frame_pose
from edge.vision.render import colorize_depth, colorize_depth_bgr

PANEL_W, PANEL_H = 400, 300


FONT = cv2.FONT_HERSHEY_SIMPLEX
TEXT_BGR = (255, 255, 255)
OUTLINE_BGR = (0, 0, 0)
_OUTLINE_KERNEL = np.ones((3, 3), np.uint8)


def draw_label(
    img: NDArray[np.uint8], s: str, org: tuple[int, int], scale: float = 0.55, outline_px: int = 2
) -> None:
    """Light text with a dark outline ``outline_px`` wide, readable on any depth colour.

    The outline is the text's own mask grown (dilated), not the text drawn again thicker: OpenCV 5's
    putText renders a thicker line as a bolder font with wider advances, so a thick dark pass drifts
    right of the thin light one along the string (8 px over 24 characters at 0.6)."""
    (w, h), base = cv2.getTextSize(s, FONT, scale, 1)
    pad = outline_px + 2
    x0, y0 = max(0, org[0] - pad), max(0, org[1] - h - pad)
    x1, y1 = min(img.shape[1], org[0] + w + pad), min(img.shape[0], org[1] + base + pad)
    if x1 <= x0 or y1 <= y0:
        return
    box = img[y0:y1, x0:x1]  # only the label's box is worked on
    mask = np.zeros(box.shape[:2], np.uint8)
    cv2.putText(mask, s, (org[0] - x0, org[1] - y0), FONT, scale, 255, 1, cv2.LINE_AA)
    halo = cv2.dilate(mask, _OUTLINE_KERNEL, iterations=outline_px)
    for coverage, colour in ((halo, OUTLINE_BGR), (mask, TEXT_BGR)):
        a = (coverage.astype(np.float32) / 255.0)[:, :, None]
        blended = box.astype(np.float32) * (1.0 - a) + np.asarray(colour, np.float32) * a
        np.copyto(box, blended.astype(np.uint8), where=coverage[:, :, None] > 0)


_text = draw_label


def _view_panels(
    capture: Capture, m: Measurement, roi: RoiStage | None, rig: RigSection
) -> list[NDArray[np.uint8]]:
    panels = []
    views = {v.angle_deg: v for v in m.debug.get("views", [])}
    for fr in capture.frames:
        rgb = colorize_depth(fr.depth_m)
        bgr = np.ascontiguousarray(rgb[:, :, ::-1], dtype=np.uint8)
        view = views.get(fr.angle_deg)
        boxes = view.roi if view is not None else []
        if not boxes and roi is not None:
            boxes = roi.boxes(fr.depth_m, capture.intrinsics, frame_pose(fr, rig))
        for b in boxes:
            colour = (0, 255, 0) if b.label in ("bag", "station") else (0, 165, 255)
            cv2.rectangle(bgr, (b.x0, b.y0), (b.x1 - 1, b.y1 - 1), colour, 2)
            _text(bgr, f"{b.label} {b.score:.2f}" if b.label != "station" else "ROI", (b.x0 + 4, b.y0 + 18))
        small = np.asarray(cv2.resize(bgr, (PANEL_W, PANEL_H), interpolation=cv2.INTER_AREA), np.uint8)
        _text(small, f"{fr.angle_deg:+g} deg", (8, 22), 0.6)
        panels.append(small)
    return panels


def _top_panel(m: Measurement, width: int) -> NDArray[np.uint8]:
    h_px = PANEL_H + 60
    img = np.full((h_px, width, 3), 40, np.uint8)
    cloud, bag, height, grid = (m.debug.get(k) for k in ("cloud", "bag", "height", "grid"))
    if cloud is None or grid is None or bag is None or height is None:
        _text(img, f"{m.status}: {m.reason.slug} - {m.message}"[:90], (10, 30))
        return img
    hx, hy = grid.half_length_m, grid.half_width_m
    scale = min((width - 20) / (2 * hx), (h_px - 60) / (2 * hy))

    def to_px(xy: NDArray[np.float64]) -> NDArray[np.int32]:
        px = np.empty_like(xy)
        px[:, 0] = width / 2 + xy[:, 0] * scale
        px[:, 1] = (h_px - 40) / 2 + 10 - xy[:, 1] * scale  # world Y up on the page
        return px.astype(np.int32)

    pts = cloud.points
    step = max(1, pts.shape[0] // 60000)
    sel = np.zeros(pts.shape[0], bool)
    sel[::step] = True
    px = to_px(pts[sel, :2])
    h = np.clip(height[sel] / max(float(height[bag].max()), 1e-3), 0, 1)
    colours = cv2.applyColorMap((h * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_VIRIDIS).reshape(
        -1, 3
    )
    colours[~bag[sel]] = (colours[~bag[sel]] * 0.35).astype(np.uint8)
    ok = (px[:, 0] >= 0) & (px[:, 0] < width) & (px[:, 1] >= 0) & (px[:, 1] < h_px)
    img[px[ok, 1], px[ok, 0]] = colours[ok]
    if m.dims is not None:
        corners = to_px(np.array(m.dims.corners_xy_m))
        cv2.polylines(img, [corners.reshape(-1, 1, 2)], True, (0, 0, 255), 2, cv2.LINE_AA)
        d = m.dims
        _text(
            img,
            f"L {d.length_mm:.1f} mm   W {d.width_mm:.1f} mm   H {d.height_mm:.1f} mm   "
            f"V {d.volume_l:.2f} l   yaw {d.yaw_deg:+.1f} deg",
            (10, h_px - 14),
            0.6,
        )
    else:
        _text(img, f"{m.status}: {m.reason.slug} - {m.message}"[:90], (10, h_px - 14))
    _text(img, "fused cloud, top view (world X right)", (10, 22))
    return img


def write_snapshot(
    path: str | Path, capture: Capture, m: Measurement, roi: RoiStage | None, rig: RigSection
) -> Path:
    """Compose and write the snapshot PNG; returns its path."""
    panels = _view_panels(capture, m, roi, rig)
    row = np.concatenate(panels, axis=1) if panels else np.zeros((PANEL_H, PANEL_W, 3), np.uint8)
    top = _top_panel(m, row.shape[1])
    sheet = np.concatenate([row, top], axis=0)
    p = Path(path)
    if not cv2.imwrite(str(p), sheet):
        raise EdgeError(f"{p}: could not write the snapshot PNG")
    return p


def result_text(result: BagResult) -> str:
    """One line saying how the bag ended: its dimensions when ok, else its status, reason and message."""
    if result.status is ResultStatus.OK:
        text = f"ok   L {result.length_mm:.1f} mm   W {result.width_mm:.1f} mm   H {result.height_mm:.1f} mm"
        return text + (f"   V {result.volume_l:.2f} l" if result.volume_l is not None else "")
    return f"{result.status.slug}: {result.reason.slug} - {result.message}"[:110]


def write_bag_picture(path: str | Path, capture: Capture, result: BagResult, title: str) -> Path:
    """The picture the station keeps of each bag: every view's depth in false colour with its angle,
    and a strip with ``title`` and the result.  The station's process has the views and the result,
    not the worker's fused cloud, so the fused top view is `write_snapshot`'s (``edge measure``)."""
    panels = []
    for fr in capture.frames:
        small = np.asarray(
            cv2.resize(colorize_depth_bgr(fr.depth_m), (PANEL_W, PANEL_H), interpolation=cv2.INTER_AREA),
            np.uint8,
        )
        draw_label(small, f"{fr.angle_deg:+g} deg", (8, 22), 0.6)
        panels.append(small)
    row = np.concatenate(panels, axis=1) if panels else np.zeros((PANEL_H, PANEL_W, 3), np.uint8)
    strip = np.full((64, row.shape[1], 3), 40, np.uint8)
    draw_label(strip, title, (10, 24))
    draw_label(strip, result_text(result), (10, 52), 0.6)
    p = Path(path)
    if not cv2.imwrite(str(p), np.concatenate([row, strip], axis=0)):
        raise EdgeError(f"{p}: could not write the bag's picture")
    return p


def write_depth_preview(depth_png: Path, depth_m: NDArray[np.floating]) -> Path:
    """The false-colour companion of a kept 16-bit depth PNG (which an image viewer shows black):
    ``depth_0.png`` -> ``depth_0_colour.png``, near red, far blue, no data black."""
    out = depth_png.with_name(f"{depth_png.stem}_colour.png")
    if not cv2.imwrite(str(out), colorize_depth_bgr(depth_m)):
        raise EdgeError(f"{out}: could not write the depth preview")
    return out


def write_mesh(path: str | Path, m: Measurement, alpha_m: float, voxel_m: float = 0.004) -> dict[str, object]:
    """α-shape mesh of the bag's points (voxel-downsampled first: α-shapes are slow and not watertight)."""
    import open3d as o3d

    cloud, bag = m.debug.get("cloud"), m.debug.get("bag")
    if cloud is None or bag is None:
        raise EdgeError(f"{path}: no bag points to mesh ({m.status}: {m.message})")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points[bag]))
    pcd = pcd.voxel_down_sample(voxel_m)
    mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_alpha_shape(pcd, alpha_m)
    mesh.compute_vertex_normals()
    if not o3d.io.write_triangle_mesh(Path(path), mesh):
        raise EdgeError(f"{path}: could not write the mesh")
    watertight = bool(mesh.is_watertight())
    info: dict[str, object] = {"mesh": str(path), "triangles": len(mesh.triangles), "watertight": watertight}
    if watertight:
        info["mesh_volume_l"] = round(float(mesh.get_volume()) * 1000.0, 3)
    return info
