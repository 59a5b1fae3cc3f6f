"""The detector's dataset on disk, in the YOLO txt layout labelling tools read and write.

    root/
      classes.txt            one class name a line (bag, bag_partial)
      data.yaml              path, train, val, nc, names (the Ultralytics / LabelImg convention)
      images/{train,val}/    colour-rendered depth images (PNG)
      labels/{train,val}/    one ``<class> <cx> <cy> <w> <h>`` line per box, normalised to 0..1

`render_sim_dataset` fills it from the simulated station; users may drop their own labelled
renders (from `edge detect --snapshot` or `colorize_depth`) into the same folders and retrain.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from edge.errors import EdgeError
from edge.log import get_logger
from edge.vision.capture import Intrinsics
from edge.vision.detector.spec import CLASSES
from edge.vision.render import colorize_depth

if TYPE_CHECKING:
    from edge.vision.sim_artefacts import SensorArtefacts

log = get_logger("vision.detector.dataset")

SPLITS = ("train", "val")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
STANDARD_ANGLES_DEG = (-60.0, 0.0, 60.0)
MAX_RANDOM_ANGLE_DEG = 80.0
MIN_BOX_PX = 2.0
# The scenes `edge bench detector` measures mAP on; no training or validation data may come from it.
HELDOUT_SEED = 424_242
# 16:9 depth streams (a D4xx's 848×480 and 424×240; real clouds re-gridded into images are ~16:9 too):
# the letterboxed views the detector must also take.  ~90° across, as those modes are.
WIDE_VIEWS: tuple[Intrinsics, ...] = (
    Intrinsics(width=848, height=480, fx=424.0, fy=424.0, cx=423.5, cy=239.5),
    Intrinsics(width=424, height=240, fx=212.0, fy=212.0, cx=211.5, cy=119.5),
)


class DatasetError(EdgeError, ValueError):
    """A dataset directory, image or label file is unusable."""


class LabelBoxLike(Protocol):
    """The simulator's label box, typed structurally so this module need not import the simulator."""

    @property
    def label(self) -> str: ...
    @property
    def x0(self) -> float: ...
    @property
    def y0(self) -> float: ...
    @property
    def x1(self) -> float: ...
    @property
    def y1(self) -> float: ...


@dataclass(frozen=True)
class Sample:
    """One labelled image: boxes as (N, 5) rows of class id, x0, y0, x1, y1 in that image's pixels."""

    image_path: Path
    width_px: int
    height_px: int
    boxes: NDArray[np.float32]


def boxes_to_yolo_lines(boxes: NDArray[np.floating], width_px: int, height_px: int) -> list[str]:
    """YOLO label lines for (N, 5) class, x0, y0, x1, y1 pixel rows."""
    lines = []
    for cls, x0, y0, x1, y1 in np.asarray(boxes, dtype=np.float64):
        cx, cy = (x0 + x1) / 2 / width_px, (y0 + y1) / 2 / height_px
        w, h = (x1 - x0) / width_px, (y1 - y0) / height_px
        lines.append(f"{int(cls)} {cx:.6f} {cy:.6f} {w:.6f} {h:.6f}")
    return lines


def parse_yolo_labels(
    text: str, width_px: int, height_px: int, where: str, num_classes: int
) -> NDArray[np.float32]:
    """(N, 5) class, x0, y0, x1, y1 pixel rows from a YOLO label file's text; errors name file and line."""
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split()
        if len(parts) != 5:
            raise DatasetError(
                f"{where}:{lineno}: expected 5 fields '<class> <cx> <cy> <w> <h>', got {len(parts)}"
            )
        try:
            cls = int(parts[0])
            cx, cy, w, h = (float(p) for p in parts[1:])
        except ValueError:
            raise DatasetError(
                f"{where}:{lineno}: fields must be an integer class and four numbers: {line!r}"
            ) from None
        if not 0 <= cls < num_classes:
            raise DatasetError(f"{where}:{lineno}: class {cls} is outside 0..{num_classes - 1}")
        values = np.array([cx, cy, w, h])
        if not np.all(np.isfinite(values)) or np.any(values < 0) or np.any(values > 1) or w <= 0 or h <= 0:
            raise DatasetError(
                f"{where}:{lineno}: box {cx} {cy} {w} {h} must be normalised to 0..1 with w, h > 0"
            )
        rows.append(
            [
                cls,
                (cx - w / 2) * width_px,
                (cy - h / 2) * height_px,
                (cx + w / 2) * width_px,
                (cy + h / 2) * height_px,
            ]
        )
    return np.asarray(rows, dtype=np.float32).reshape(-1, 5)


def write_dataset_meta(root: Path, classes: Sequence[str] = CLASSES) -> None:
    """classes.txt and data.yaml for a dataset root."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "classes.txt").write_text("".join(f"{c}\n" for c in classes))
    names = ", ".join(classes)
    (root / "data.yaml").write_text(
        f"path: {root.resolve()}\ntrain: images/train\nval: images/val\n"
        f"nc: {len(classes)}\nnames: [{names}]\n"
    )


def write_sample(
    root: Path, split: str, name: str, rgb: NDArray[np.uint8], boxes: NDArray[np.floating]
) -> Path:
    """Write one rendered RGB image and its labels; returns the image path."""
    if split not in SPLITS:
        raise DatasetError(f"split must be one of {SPLITS}, got {split!r}")
    img_dir, lbl_dir = root / "images" / split, root / "labels" / split
    img_dir.mkdir(parents=True, exist_ok=True)
    lbl_dir.mkdir(parents=True, exist_ok=True)
    image_path = img_dir / f"{name}.png"
    cv2.imwrite(str(image_path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    lines = boxes_to_yolo_lines(boxes, rgb.shape[1], rgb.shape[0])
    (lbl_dir / f"{name}.txt").write_text("".join(f"{ln}\n" for ln in lines))
    return image_path


def read_classes(root: Path) -> tuple[str, ...]:
    """The class names of a dataset root, checked against the detector's classes."""
    path = root / "classes.txt"
    if not path.is_file():
        raise DatasetError(f"{path}: missing; a dataset root needs classes.txt (one class a line)")
    classes = tuple(line.strip() for line in path.read_text().splitlines() if line.strip())
    if classes != CLASSES:
        raise DatasetError(f"{path}: classes {list(classes)} differ from the detector's {list(CLASSES)}")
    return classes


def read_split(root: str | Path, split: str) -> list[Sample]:
    """Every labelled image of one split; an image with no label file is a negative (no boxes)."""
    root = Path(root)
    classes = read_classes(root)
    img_dir = root / "images" / split
    if not img_dir.is_dir():
        raise DatasetError(f"{img_dir}: missing; expected images/{split}/ under the dataset root")
    samples = []
    for image_path in sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
        if image is None:
            raise DatasetError(f"{image_path}: not a readable image")
        h, w = image.shape[:2]
        label_path = root / "labels" / split / f"{image_path.stem}.txt"
        text = label_path.read_text() if label_path.is_file() else ""
        boxes = parse_yolo_labels(text, w, h, str(label_path), len(classes))
        samples.append(Sample(image_path=image_path, width_px=w, height_px=h, boxes=boxes))
    if not samples:
        raise DatasetError(f"{img_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return samples


def load_rgb(path: Path) -> NDArray[np.uint8]:
    """An image file as H×W×3 RGB."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{path}: not a readable image")
    return np.ascontiguousarray(image[:, :, ::-1])


def label_boxes_to_array(boxes: Sequence[LabelBoxLike]) -> NDArray[np.float32]:
    """Simulator `LabelBox`es as (N, 5) class id, x0, y0, x1, y1 rows; slivers under 2 px are dropped."""
    rows = []
    for b in boxes:
        if b.label not in CLASSES:
            raise DatasetError(f"simulator label {b.label!r} is not one of {list(CLASSES)}")
        if b.x1 - b.x0 < MIN_BOX_PX or b.y1 - b.y0 < MIN_BOX_PX:
            continue  # a bag showing a pixel or two at an edge: nothing a detector could learn from
        rows.append([CLASSES.index(b.label), b.x0, b.y0, b.x1, b.y1])
    return np.asarray(rows, dtype=np.float32).reshape(-1, 5)


def scene_angles_deg(rng: np.random.Generator, cut: bool | None) -> list[float]:
    """Two views per scene: a station angle (0° when the top view is forced cut) and one anywhere in ±80°."""
    standard = 0.0 if cut else float(rng.choice(STANDARD_ANGLES_DEG))
    other = float(np.round(rng.uniform(-MAX_RANDOM_ANGLE_DEG, MAX_RANDOM_ANGLE_DEG), 1))
    return [standard, other]


def variant_rng(seed: int) -> np.random.Generator:
    """The generator that picks each scene's artefacts and camera: not the scene stream's, so a dataset
    or held-out set without variants has exactly the scenes it had before variants existed."""
    return np.random.default_rng([seed, 7])


def scene_variant(
    rng: np.random.Generator, artefact_fraction: float, wide_fraction: float
) -> tuple[SensorArtefacts | None, Intrinsics | None]:
    """One scene's real stereo artefacts (or none) and 16:9 camera (or None: the station's 640×480).

    Draws the same amount from ``rng`` whatever it picks, so the variants of later scenes do not
    depend on the fractions' outcomes."""
    from edge.vision.sim_artefacts import random_artefacts

    pick_art, pick_wide = rng.random(2)
    artefacts = random_artefacts(rng)
    wide = WIDE_VIEWS[int(rng.integers(0, len(WIDE_VIEWS)))]
    return (
        artefacts if pick_art < artefact_fraction else None,
        wide if pick_wide < wide_fraction else None,
    )


def with_variant(spec: Any, artefacts: SensorArtefacts | None, intrinsics: Intrinsics | None) -> Any:
    """``spec`` (a `SceneSpec`) with the variant's artefacts and camera."""
    spec = replace(spec, artefacts=artefacts)
    return spec if intrinsics is None else replace(spec, intrinsics=intrinsics)


def _check_render_request(
    n_images: int, seed: int, split: str, artefact_fraction: float, wide_fraction: float
) -> None:
    """Refuse a render request `render_sim_dataset` cannot honour, naming the value."""
    if n_images < 1:
        raise DatasetError(f"number of images must be at least 1, got {n_images}")
    if seed < 0:
        raise DatasetError(f"seed must be non-negative, got {seed}")
    if seed == HELDOUT_SEED:
        raise DatasetError(
            f"seed {seed} is the held-out seed of `edge bench detector`; "
            "rendering data from it would train on the test set"
        )
    if split not in SPLITS:
        raise DatasetError(f"split must be one of {SPLITS}, got {split!r}")
    for name, fraction in (("artefact fraction", artefact_fraction), ("wide fraction", wide_fraction)):
        if not 0.0 <= fraction <= 1.0:
            raise DatasetError(f"{name} must be in [0, 1], got {fraction}")


def render_sim_dataset(
    root: str | Path,
    n_images: int,
    seed: int,
    split: str,
    cut_fraction: float = 0.3,
    artefact_fraction: float = 0.0,
    wide_fraction: float = 0.0,
) -> list[Sample]:
    """Render ``n_images`` labelled views of random simulated scenes into one split of ``root``.

    A third of the scenes have the station bag forced cut by the top view's edge, so the
    `bag_partial` class is well represented; the others leave the cut to chance.  The labels are the
    simulator's (`edge.vision.sim`): each box spans the bag's pixels that carry depth, and a bag is
    `bag_partial` when the image edge cuts it or it runs into the left stereo no-data band; the
    held-out set of `edge bench detector` is labelled by the same rule.

    ``artefact_fraction`` of the scenes get real stereo artefacts (`sim_artefacts.random_artefacts`:
    holes on print, edge streaks, floor relief, sparse data) and ``wide_fraction`` a 16:9 camera
    (`WIDE_VIEWS`, letterboxed for the network); both are drawn from `variant_rng`, so with neither
    the dataset is the one this seed always gave.  Their images are named ``..._a`` and ``..._w``.
    """
    from edge.vision.sim import random_scene, render_views  # type: ignore[import-untyped,unused-ignore]

    _check_render_request(n_images, seed, split, artefact_fraction, wide_fraction)
    root = Path(root)
    if (root / "classes.txt").is_file():
        read_classes(root)  # adding to an existing dataset: its classes must be the detector's
    write_dataset_meta(root)
    rng = np.random.default_rng(seed)
    variants = variant_rng(seed)
    samples: list[Sample] = []
    scene = 0
    while len(samples) < n_images:
        cut: bool | None = True if rng.random() < cut_fraction else None
        spec = random_scene(rng, cut=cut)
        artefacts, wide = scene_variant(variants, artefact_fraction, wide_fraction)
        spec = with_variant(spec, artefacts, wide)
        tag = ("_a" if artefacts is not None else "") + ("_w" if wide is not None else "")
        views = render_views(spec, rng, angles_deg=scene_angles_deg(rng, cut))
        for k, view in enumerate(views):
            if len(samples) >= n_images:
                break
            rgb = colorize_depth(view.depth_m)
            boxes = label_boxes_to_array(view.boxes)
            name = f"s{seed}_{scene:05d}_{k}_{view.angle_deg:+06.1f}{tag}"  # k: two views may share an angle
            path = write_sample(root, split, name, rgb, boxes)
            samples.append(
                Sample(image_path=path, width_px=rgb.shape[1], height_px=rgb.shape[0], boxes=boxes)
            )
        scene += 1
        if scene % 200 == 0:
            log.info("dataset_progress", split=split, images=len(samples), of=n_images)
    return samples
