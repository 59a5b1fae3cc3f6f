"""PNG reports a person checks at a glance: one per calibration run, beside its JSON file."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.calibration.plane import BeltView, PlaneCalibration, residual_image
from edge.calibration.rig import RigCalibration
from edge.calibration.scale import AXES, ScaleCalibration
from edge.errors import CalibrationError
from edge.vision.plane import BeltPlane

Image = NDArray[np.uint8]
WHITE, BLACK, GREY = (255, 255, 255), (0, 0, 0), (150, 150, 150)
RED, GREEN, BLUE = (40, 40, 220), (40, 160, 40), (200, 120, 30)
FONT = cv2.FONT_HERSHEY_SIMPLEX


def _canvas(width: int, height: int) -> Image:
    return np.full((height, width, 3), 255, np.uint8)


def _text(
    img: Image,
    text: str,
    xy: tuple[int, int],
    scale: float = 0.5,
    colour: tuple[int, int, int] = BLACK,
    thick: int = 1,
) -> None:
    cv2.putText(img, text, xy, FONT, scale, colour, thick, cv2.LINE_AA)


def _lines(img: Image, lines: list[str], x: int, y: int, step: int = 20) -> None:
    for i, line in enumerate(lines):
        _text(img, line, (x, y + i * step))


def _write(path: Path, img: Image) -> Path:
    if not cv2.imwrite(str(path), img):
        raise CalibrationError(f"{path}: could not write the PNG report")
    return path


def plane_report(path: Path, views: list[BeltView], cal: PlaneCalibration) -> Path:
    """Each view's residual to the calibrated plane (blue below, red above, ±5 mm full scale)."""
    plane = BeltPlane.from_coeffs(cal.coeffs)
    tile_w, tile_h = 320, 240
    shown = views[:6]
    cols = min(3, len(shown))
    rows = math.ceil(len(shown) / cols)
    img = _canvas(max(cols * tile_w, 760), 130 + rows * (tile_h + 24))
    _text(img, "edge calibrate plane", (10, 24), 0.7, thick=2)
    a, b, c, d = cal.coeffs
    _lines(
        img,
        [
            f"plane {a:+.5f} x {b:+.5f} y {c:+.5f} z {d:+.5f} = 0  (metres)",
            f"residual rms {cal.rms_mm:.2f} mm, p95 {cal.p95_mm:.2f} mm, max {cal.max_mm:.2f} mm, "
            f"{cal.points} points",
            f"tilt about X {cal.tilt_about_x_deg:+.3f} deg, about Y {cal.tilt_about_y_deg:+.3f} deg; "
            "colour: blue -5 mm .. red +5 mm",
        ],
        10,
        50,
    )
    for i, v in enumerate(shown):
        res = residual_image(v, plane)
        norm = np.clip((np.nan_to_num(res, nan=0.0) + 5.0) / 10.0 * 255.0, 0, 255).astype(np.uint8)
        col = cv2.applyColorMap(norm, cv2.COLORMAP_JET)
        col[np.isnan(res)] = GREY
        tile = cv2.resize(col, (tile_w, tile_h), interpolation=cv2.INTER_NEAREST)
        x0, y0 = (i % cols) * tile_w, 130 + (i // cols) * (tile_h + 24)
        img[y0 + 20 : y0 + 20 + tile_h, x0 : x0 + tile_w] = tile
        rms = cal.per_view_rms_mm.get(f"{v.capture}@{v.angle_deg:g}", 0.0)
        _text(
            img,
            f"{v.capture} @ {v.angle_deg:g} deg: rms {rms:.2f} mm",
            (x0 + 4, y0 + 14),
            0.42,
        )
    return _write(path, img)


def scale_report(path: Path, cal: ScaleCalibration) -> Path:
    """Per capture and axis, the error before (red) and after (green) the correction."""
    n = len(cal.measured)
    img = _canvas(900, 520)
    _text(img, "edge calibrate scale", (10, 24), 0.7, thick=2)
    r = cal.reference
    lines = [f"reference {r.length_mm:g} x {r.width_mm:g} x {r.height_mm:g} mm, {n} capture(s)"]
    for a in AXES:
        lines.append(
            f"{a:6s} factor {cal.factors[a]:.5f}   RMSE before {cal.before[a]['rmse_mm']:.2f} mm -> "
            f"after {cal.after[a]['rmse_mm']:.2f} mm   max {cal.before[a]['max_abs_mm']:.2f} -> "
            f"{cal.after[a]['max_abs_mm']:.2f} mm"
        )
    _lines(img, lines, 10, 50)
    errs = [abs(row[f"{a}_error_before_mm"]) for row in cal.measured for a in AXES]
    full = max(2.0, max(errs) * 1.2)
    top, bottom = 160, 480
    mid = (top + bottom) // 2
    for gi, a in enumerate(AXES):
        x0 = 40 + gi * 290
        cv2.line(img, (x0, mid), (x0 + 260, mid), BLACK, 1)
        cv2.rectangle(img, (x0, top), (x0 + 260, bottom), GREY, 1)
        _text(img, f"{a} error (mm), +-{full:.1f} full scale", (x0, top - 8), 0.45)
        w = max(2, int(240 / max(1, n) / 2))
        for i, row in enumerate(cal.measured):
            for k, (key, colour) in enumerate(
                ((f"{a}_error_before_mm", RED), (f"{a}_error_after_mm", GREEN))
            ):
                e = float(row[key])
                x = x0 + 10 + i * 2 * w + k * w
                y = int(mid - e / full * (mid - top))
                cv2.rectangle(img, (x, min(y, mid)), (x + w - 2, max(y, mid)), colour, -1)
    _text(img, "red: before, green: after; one pair of bars per capture", (10, 505), 0.45)
    return _write(path, img)


def rig_report(path: Path, cal: RigCalibration, nominal_radius_m: float, nominal_axis_m: float) -> Path:
    """Side view along the rail axis: configured (grey) and calibrated (blue) camera positions."""
    img = _canvas(900, 640)
    _text(img, "edge calibrate rig (view along the rail axis X)", (10, 24), 0.7, thick=2)
    scale = 330.0 / max(cal.radius_m, nominal_radius_m, 0.1)
    ox, oy = 450, 520  # world origin (belt below the axis) on the canvas

    def px(y_m: float, z_m: float) -> tuple[int, int]:
        return int(ox + y_m * scale), int(oy - z_m * scale)

    cv2.line(img, px(-1.2 * cal.radius_m, 0.0), px(1.2 * cal.radius_m, 0.0), BLACK, 2)
    _text(img, "belt", px(1.0 * cal.radius_m, 0.0), 0.45)
    for r_m, h_m, colour in (
        (nominal_radius_m, nominal_axis_m, GREY),
        (cal.radius_m, cal.axis_height_m, BLUE),
    ):
        r_px = int(r_m * scale)
        cv2.ellipse(img, px(0.0, h_m), (r_px, r_px), 0.0, 180.0, 360.0, colour, 1, cv2.LINE_AA)  # the rail
        cv2.circle(img, px(0.0, h_m), 3, colour, -1)
    for key, off in cal.angle_offsets_deg.items():
        nominal = float(key)
        for ang, r_m, h_m, colour in (
            (nominal, nominal_radius_m, nominal_axis_m, GREY),
            (nominal + off, cal.radius_m, cal.axis_height_m, BLUE),
        ):
            t = math.radians(ang)
            cam = px(r_m * math.sin(t), h_m + r_m * math.cos(t))
            cv2.line(img, cam, px(0.0, h_m), colour, 1, cv2.LINE_AA)
            cv2.circle(img, cam, 6, colour, -1)
        t = math.radians(nominal)
        lx, ly = px(1.12 * cal.radius_m * math.sin(t), cal.axis_height_m + 1.12 * cal.radius_m * math.cos(t))
        _text(
            img,
            f"{key} deg: {off:+.3f} (sd {cal.offset_spread_deg[key]:.3f})",
            (int(np.clip(lx - 90, 5, 670)), max(50, ly - 12)),
            0.45,
        )
    res = cal.residuals
    _lines(
        img,
        [
            f"radius {cal.radius_m * 1000:.1f} mm (was {nominal_radius_m * 1000:.1f}), axis height "
            f"{cal.axis_height_m * 1000:.1f} mm (was {nominal_axis_m * 1000:.1f}); {cal.captures} capture(s)",
            f"residuals: belt distance rms {res['belt_distance_rms_mm']:.2f} mm, reference top Y rms "
            f"{res['top_y_rms_mm']:.2f} mm, camera twist <= {res['camera_tilt_x_max_deg']:.3f} deg",
            "grey: configured rig, blue: calibrated rig",
        ],
        10,
        565,
    )
    return _write(path, img)
