"""The `[vision.detector]` config section."""

from __future__ import annotations

from pathlib import Path

import pytest

from edge.config import load_config
from edge.errors import ConfigError


def test_defaults(tmp_path: Path) -> None:
    path = tmp_path / "station.toml"
    path.write_text("[vision]\nroi = 'detector'\n")
    section = load_config(path).vision.detector
    assert section.model_path is None
    assert (section.score_threshold, section.nms_iou, section.threads) == (0.3, 0.45, 1)
    assert section.graph == "auto"


def test_values_are_read(tmp_path: Path) -> None:
    path = tmp_path / "station.toml"
    path.write_text(
        "[vision.detector]\nmodel_path = 'm.onnx'\nscore_threshold = 0.5\nthreads = 2\ngraph = 'plain'\n"
    )
    section = load_config(path).vision.detector
    assert (section.model_path, section.score_threshold, section.threads) == ("m.onnx", 0.5, 2)
    assert section.graph == "plain"


@pytest.mark.parametrize(
    ("line", "key"),
    [
        ("score_threshold = 1.5", "score_threshold"),
        ("threads = 0", "threads"),
        ("nms = 0.5", "nms"),
        ("graph = 'gpu'", "graph"),
    ],
)
def test_bad_values_name_the_key(tmp_path: Path, line: str, key: str) -> None:
    path = tmp_path / "station.toml"
    path.write_text(f"[vision.detector]\n{line}\n")
    with pytest.raises(ConfigError, match=rf"vision\.detector\.{key}"):
        load_config(path)
