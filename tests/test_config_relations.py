"""Relations between config keys: every min/max pair, and the relations across sections
(`edge.config_base.Section`, `edge.config_relations`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel
from typer.testing import CliRunner

from edge.cli import app
from edge.config import StationConfig, config_from_dict
from edge.config_base import Section, ordered_pairs
from edge.errors import ConfigError


def _sections(
    model: type[BaseModel], path: tuple[str, ...] = ()
) -> list[tuple[tuple[str, ...], type[BaseModel]]]:
    """Every section class reachable from ``model`` through plain section fields, with its path."""
    out = []
    for name, info in model.model_fields.items():
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, Section):
            out.append(((*path, name), ann))
            out.extend(_sections(ann, (*path, name)))
    return out


def _nested(path: tuple[str, ...], values: dict[str, Any]) -> dict[str, Any]:
    doc: dict[str, Any] = values
    for part in reversed(path):
        doc = {part: doc}
    return doc


def _bounds(model: type[BaseModel], *keys: str) -> tuple[float, float]:
    """The values every one of ``keys`` allows on its own (the tightest of their ge/gt and le/lt)."""
    bottom, top = -1e6, 1e6
    for key in keys:
        for m in model.model_fields[key].metadata:
            for attr in ("ge", "gt"):
                if getattr(m, attr, None) is not None:
                    bottom = max(bottom, float(getattr(m, attr)))
            for attr in ("le", "lt"):
                if getattr(m, attr, None) is not None:
                    top = min(top, float(getattr(m, attr)))
    return bottom, top


PAIRS = [
    (path, low, high, strict)
    for path, model in _sections(StationConfig)
    for low, high, strict in ordered_pairs(model)
]


def test_the_pair_rule_finds_the_ranges_and_not_two_pins() -> None:
    found = {(".".join(p), low, high) for p, low, high, _ in PAIRS}
    assert ("vision.limits", "min_length_mm", "max_length_mm") in found  # the case that passed before
    assert ("vision", "min_range_m", "max_range_m") in found
    assert ("motion.rail", "soft_min_deg", "soft_max_deg") in found
    assert ("modbus.client", "backoff_initial_s", "backoff_max_s") in found
    assert ("sparkplug", "reconnect_initial_s", "reconnect_max_s") in found
    assert not any("pin" in low for _, low, _, _ in PAIRS)  # limit_min_pin / limit_max_pin: two pins


@pytest.mark.parametrize(
    ("path", "low", "high", "strict"), PAIRS, ids=[f"{'.'.join(p)}.{lo}" for p, lo, _, _ in PAIRS]
)
def test_every_range_given_as_two_keys_must_be_a_range(
    path: tuple[str, ...], low: str, high: str, strict: bool
) -> None:
    model: type[BaseModel] = StationConfig
    for part in path:
        model = model.model_fields[part].annotation  # type: ignore[assignment]
    bottom, top = _bounds(model, low, high)
    lo, hi = bottom + 0.4 * (top - bottom), bottom + 0.6 * (top - bottom)  # inside both keys' own ranges
    base: dict[str, Any] = {}
    with pytest.raises(ConfigError) as info:  # swapped: the low end above the high
        config_from_dict(_nested(path, {**base, low: hi, high: lo}))
    assert low in str(info.value) and high in str(info.value)
    assert ("must be below" if strict else "must not exceed") in str(info.value)
    if strict:  # equal is no range either
        with pytest.raises(ConfigError, match=f"{low} .* must be below {high}"):
            config_from_dict(_nested(path, {**base, low: hi, high: hi}))
    else:
        config_from_dict(_nested(path, {**base, low: hi, high: hi}))  # a backoff that starts at its cap


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        (
            {"vision": {"limits": {"min_height_mm": 10.0}}},
            "min_height_mm 10 mm must be above vision.min_object_height_m (12 mm)",
        ),
        (
            {"vision": {"limits": {"max_width_mm": 1100.0}}},
            "max_width_mm 1100 mm is wider than the station's short side (1000 mm",
        ),
        (
            {"vision": {"limits": {"max_length_mm": 1600.0}}},
            "max_length_mm 1600 mm is longer than the station's diagonal (1562 mm",
        ),
        (
            {"vision": {"limits": {"min_width_mm": 500.0, "max_length_mm": 450.0}}},
            "min_width_mm 500 mm must be below max_length_mm 450 mm",
        ),
        (
            {"vision": {"max_range_m": 0.7}},
            "vision.max_range_m 0.7 m does not reach the belt from rig angle -60 deg (0.750 m away",
        ),
        (
            {"vision": {"min_range_m": 0.4}},
            "vision.min_range_m 0.4 m cuts off the top of a bag of vision.limits.max_height_mm 400 mm "
            "seen from rig angle 0 deg (0.350 m away)",
        ),
        (
            {
                "rig": {"angles_deg": [-60.0, 0.0, 60.0], "angle_offsets_deg": {"60.0": 1.5}},
                "motion": {"rail": {"soft_max_deg": 61.0}},
            },
            "rig.angles_deg 60 deg (with its offset, 61.5 deg) is outside motion.rail's soft limits "
            "-90..61 deg",
        ),
        ({"safety": {"poll_s": 0.5}}, "safety.estop_healthy.max_age_s 0.5 s must exceed safety.poll_s 0.5 s"),
        (
            {"modbus": {"mode": "client", "client": {"poll_interval_s": 2.0}}},
            "safety.plc_heartbeat_fresh.timeout_s 1 s must exceed modbus.client.poll_interval_s 2 s",
        ),
        (
            {"sim": {"plc_poll_s": 1.0}},
            "safety.conveyor_stopped.max_age_s 0.5 s must exceed sim.plc_poll_s 1 s",
        ),
        ({"opcua": {"port": 502}}, "modbus.port and opcua.port are both 502 on one address"),
        (
            {"modbus": {"bind_host": "0.0.0.0"}, "opcua": {"port": 502, "bind_host": "127.0.0.1"}},
            "both 502 on one address",
        ),
        (
            {"motion": {"driver": "plc-axis"}},
            "motion.plc_axis (127.0.0.1:502) is the station's own Modbus server",
        ),
        (
            {"motion": {"rail": {"homing_search_deg": 100.0}}},
            "homing_search_deg 100 deg does not reach home_switch_deg -92 deg from the far soft limit "
            "90 deg (182 deg away)",
        ),
        ({"motion": {"rail": {"stall_window_s": 0.01}}}, "stall_window_s 0.01 s must exceed poll_s 0.01 s"),
        (
            {"motion": {"lift": {"enabled": True, "homing_search_mm": 100.0}}},
            "homing_search_mm 100 mm does not reach home_switch_mm -3 mm",
        ),
    ],
)
def test_relations_between_keys_are_refused_naming_both(doc: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as info:
        config_from_dict(doc)
    assert message in str(info.value)


@pytest.mark.parametrize(
    "doc",
    [
        {"opcua": {"port": 502, "enabled": False}},  # OPC UA off: no clash
        {"opcua": {"port": 502}, "modbus": {"mode": "client"}},  # Modbus as a client serves no port
        {"modbus": {"port": 0}, "opcua": {"port": 0}},  # both pick a free port (tests)
        {"motion": {"driver": "plc-axis", "plc_axis": {"host": "192.168.10.20"}}},
        {"motion": {"driver": "plc-axis", "plc_axis": {"port": 5020}}},
        {"vision": {"limits": {"min_height_mm": 12.5}}},
        {"modbus": {"mode": "client", "client": {"poll_interval_s": 0.4}}},
    ],
)
def test_configs_near_a_relation_still_load(doc: dict[str, Any]) -> None:
    config_from_dict(doc)


def test_config_check_lists_every_broken_relation_on_its_own_line(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text(
        "[vision.limits]\nmin_length_mm = 900\nmax_length_mm = 100\nmin_height_mm = 5\n[opcua]\nport = 502\n",
        encoding="utf-8",
    )
    r = CliRunner().invoke(app, ["config", "check", str(cfg)])
    assert r.exit_code == 2
    lines = r.stderr.splitlines()
    assert lines[0] == f"error: {cfg}: invalid configuration"
    assert "  vision.limits : Value error, min_length_mm 900 mm must be below max_length_mm 100 mm" in lines
    assert "Traceback" not in r.stderr
    # the sections' own ranges come first; the relations across sections are checked once they hold
    cfg.write_text("[vision.limits]\nmin_height_mm = 5\n[opcua]\nport = 502\n", encoding="utf-8")
    r = CliRunner().invoke(app, ["config", "check", str(cfg)])
    assert r.exit_code == 2
    assert r.stderr.splitlines()[1:] == [
        "  vision.limits.min_height_mm 5 mm must be above vision.min_object_height_m (12 mm): "
        "anything lower is taken for the belt",
        "  modbus.port and opcua.port are both 502 on one address: give them different ports",
    ]


def test_the_shipped_configs_keep_every_relation() -> None:
    root = Path(__file__).resolve().parents[1]
    from edge.config import load_config

    for name in ("edge.example.toml", "edge.rig.example.toml"):
        assert isinstance(load_config(root / "deploy" / name), StationConfig)
