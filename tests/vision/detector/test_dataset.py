"""The YOLO txt dataset: round trip, and clear errors for every kind of bad file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge.vision.detector.dataset import (
    DatasetError,
    boxes_to_yolo_lines,
    parse_yolo_labels,
    read_split,
    write_dataset_meta,
    write_sample,
)


def rgb(h: int = 48, w: int = 64) -> np.ndarray:
    return np.full((h, w, 3), 100, np.uint8)


def test_write_then_read_round_trips(tmp_path: Path) -> None:
    write_dataset_meta(tmp_path)
    boxes = np.array([[0, 8, 4, 40, 30], [1, 0, 10, 16, 48]], np.float32)
    write_sample(tmp_path, "train", "a", rgb(), boxes)
    write_sample(tmp_path, "train", "b", rgb(), np.zeros((0, 5), np.float32))
    samples = read_split(tmp_path, "train")
    assert [s.image_path.name for s in samples] == ["a.png", "b.png"]
    np.testing.assert_allclose(samples[0].boxes, boxes, atol=1e-3)
    assert samples[1].boxes.shape == (0, 5)
    assert (tmp_path / "classes.txt").read_text() == "bag\nbag_partial\n"
    assert "nc: 2" in (tmp_path / "data.yaml").read_text()
    assert (tmp_path / "labels" / "train" / "a.txt").read_text().splitlines()[0] == (
        "0 0.375000 0.354167 0.500000 0.541667"
    )


def test_yolo_lines_are_normalised_centre_size() -> None:
    assert boxes_to_yolo_lines(np.array([[1, 0, 0, 320, 240]]), 640, 480) == [
        "1 0.250000 0.250000 0.500000 0.500000"
    ]


def test_an_image_without_a_label_file_is_a_negative(tmp_path: Path) -> None:
    write_dataset_meta(tmp_path)
    write_sample(tmp_path, "val", "x", rgb(), np.zeros((0, 5)))
    (tmp_path / "labels" / "val" / "x.txt").unlink()
    assert read_split(tmp_path, "val")[0].boxes.shape == (0, 5)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("0 0.5 0.5 0.2\n", r"lab.txt:1: expected 5 fields '<class> <cx> <cy> <w> <h>', got 4"),
        ("\n0 0.5 0.5 0.2 x\n", r"lab.txt:2: fields must be an integer class and four numbers"),
        ("2 0.5 0.5 0.2 0.2\n", r"lab.txt:1: class 2 is outside 0..1"),
        ("0 1.5 0.5 0.2 0.2\n", r"lab.txt:1: box 1.5 0.5 0.2 0.2 must be normalised to 0..1 with w, h > 0"),
        ("0 0.5 0.5 0 0.2\n", r"lab.txt:1: box .* must be normalised"),
        ("0 0.5 0.5 nan 0.2\n", r"lab.txt:1: box .* must be normalised"),
    ],
)
def test_bad_label_lines_name_file_and_line(text: str, message: str) -> None:
    with pytest.raises(DatasetError, match=message):
        parse_yolo_labels(text, 640, 480, "lab.txt", 2)


def test_missing_classes_file(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"classes.txt: missing; a dataset root needs classes.txt"):
        read_split(tmp_path, "train")


def test_foreign_classes_are_refused(tmp_path: Path) -> None:
    (tmp_path / "classes.txt").write_text("cat\ndog\n")
    with pytest.raises(
        DatasetError, match=r"classes \['cat', 'dog'\] differ from the detector's \['bag', 'bag_partial'\]"
    ):
        read_split(tmp_path, "train")


def test_missing_split_and_empty_split(tmp_path: Path) -> None:
    write_dataset_meta(tmp_path)
    with pytest.raises(
        DatasetError, match=r"images/val: missing; expected images/val/ under the dataset root"
    ):
        read_split(tmp_path, "val")
    (tmp_path / "images" / "val").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"images/val: no images"):
        read_split(tmp_path, "val")


def test_unreadable_image_is_named(tmp_path: Path) -> None:
    write_dataset_meta(tmp_path)
    (tmp_path / "images" / "train").mkdir(parents=True)
    (tmp_path / "images" / "train" / "broken.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match=r"broken.png: not a readable image"):
        read_split(tmp_path, "train")


def test_unknown_split_is_refused(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"split must be one of \('train', 'val'\), got 'test'"):
        write_sample(tmp_path, "test", "a", rgb(), np.zeros((0, 5)))
