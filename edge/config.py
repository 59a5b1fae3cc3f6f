"""Station configuration: one TOML file, validated at load.

Every numeric field carries its unit in ``json_schema_extra``; a validation error names the key path,
the bad value, the unit and the allowed range.  Sections owned by a subsystem live in that subsystem's
package and are collected here.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any, Literal

import structlog
from pydantic import BaseModel, Field, ValidationError, model_validator

from edge import config_relations as relations
from edge.calibration.store import calibration_dir, calibration_updates
from edge.config_base import Section
from edge.controller.config import CycleSection, JournalSection, MetricsSection, SimStationSection
from edge.errors import ConfigError
from edge.fieldbus.config import FieldbusSettings, ModbusSection, OpcUaSection
from edge.fleet.config import SparkplugSection
from edge.gpio.base import check_one_owner
from edge.gpio.config import GpioSection
from edge.maintenance.config import ControlSection
from edge.motion.config import MotionSection
from edge.safety.config import SafetySection
from edge.vision.camera.config import CameraSection
from edge.vision.config import MeasureSettings, RigSection, VisionSection

# Folding calibration in is the calibration store's job seen from the whole config: log it as such.
_calibration_log = structlog.get_logger(component="calibration.store")


class StationSection(Section):
    name: str = Field(
        "edge-station-1", min_length=1, max_length=64, description="Station name (OPC UA folder, logs)"
    )
    state_dir: str = Field(
        "state", min_length=1, description="Directory for the journal, calibration, certificates"
    )


class LoggingSection(Section):
    level: Literal["debug", "info", "warning", "error"] = "info"
    format: Literal["auto", "json", "console"] = "auto"
    journal_priority: Literal["auto", "on", "off"] = Field(
        "auto",
        description="Start each line with its sd-daemon(3) priority (<4> warning...) for journald: "
        "auto = when stderr is the journal's stream (JOURNAL_STREAM), on, off",
    )


class StationConfig(Section):
    """The whole station configuration."""

    station: StationSection = Field(default_factory=StationSection)
    rig: RigSection = Field(default_factory=RigSection)
    logging: LoggingSection = Field(default_factory=LoggingSection)
    vision: VisionSection = Field(default_factory=VisionSection)
    camera: CameraSection = Field(default_factory=lambda: CameraSection.model_validate({}))
    modbus: ModbusSection = Field(default_factory=lambda: ModbusSection.model_validate({}))
    opcua: OpcUaSection = Field(default_factory=lambda: OpcUaSection.model_validate({}))
    gpio: GpioSection = Field(default_factory=lambda: GpioSection.model_validate({}))
    motion: MotionSection = Field(default_factory=lambda: MotionSection())
    safety: SafetySection = Field(default_factory=lambda: SafetySection())
    control: ControlSection = Field(default_factory=lambda: ControlSection.model_validate({}))
    cycle: CycleSection = Field(default_factory=lambda: CycleSection.model_validate({}))
    journal: JournalSection = Field(default_factory=lambda: JournalSection.model_validate({}))
    metrics: MetricsSection = Field(default_factory=lambda: MetricsSection.model_validate({}))
    sim: SimStationSection = Field(default_factory=lambda: SimStationSection.model_validate({}))
    sparkplug: SparkplugSection = Field(default_factory=lambda: SparkplugSection.model_validate({}))

    @model_validator(mode="after")
    def _one_owner_per_pin(self) -> StationConfig:
        check_one_owner(self.gpio_pins())
        return self

    @model_validator(mode="after")
    def _sections_agree(self) -> StationConfig:
        wrong = [
            *relations.vision_relations(self.vision),
            *relations.range_relations(self.vision, self.rig),
            *relations.rig_relations(self.rig, self.motion),
            *relations.safety_relations(self.safety, self.modbus, self.sim.plc_poll_s),
            *relations.port_relations(self.modbus, self.opcua, self.motion),
        ]
        if wrong:
            raise ValueError("\n".join(wrong))  # one line each in `format_validation_error`
        return self

    def gpio_pins(self) -> list[tuple[str, int | str]]:
        """Every Pi pin this config claims, as (config key, pin)."""
        return self.gpio.claimed_pins() + self.safety.claimed_pins() + self.motion.claimed_pins()


def _field_meta(model: type[BaseModel], loc: tuple[int | str, ...]) -> tuple[str | None, str | None]:
    """(unit, allowed range) for the field at ``loc`` when it can be found."""
    current: Any = model
    info = None
    for part in loc:
        if not (isinstance(current, type) and issubclass(current, BaseModel)) or not isinstance(part, str):
            break
        info = current.model_fields.get(part)
        if info is None:
            return None, None
        current = info.annotation
    if info is None:
        return None, None
    extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
    u = extra.get("unit")
    lo = hi = None
    lo_open = hi_open = False
    for m in info.metadata:
        for attr, is_lo, open_ in (
            ("ge", True, False),
            ("gt", True, True),
            ("le", False, False),
            ("lt", False, True),
        ):
            val = getattr(m, attr, None)
            if val is not None:
                if is_lo:
                    lo, lo_open = val, open_
                else:
                    hi, hi_open = val, open_
    rng = None
    if lo is not None or hi is not None:
        left = ("(" if lo_open else "[") + (str(lo) if lo is not None else "-inf")
        right = (str(hi) if hi is not None else "inf") + (")" if hi_open else "]")
        rng = f"{left}, {right}"
    return (str(u) if u is not None else None), rng


def format_validation_error(exc: ValidationError, source: str, model: type[BaseModel] = StationConfig) -> str:
    """A readable multi-line message: one line per bad key, naming path, value, unit and range."""
    lines = [f"{source}: invalid configuration"]
    for err in exc.errors():
        loc = tuple(err["loc"])
        if err["type"] == "value_error" and "\n" in err["msg"]:  # several relations broken at once
            where = ".".join(str(p) for p in loc)
            text = err["msg"].removeprefix("Value error, ")
            lines.extend(f"  {where + ' : ' if where else ''}{line}" for line in text.splitlines())
            continue
        if err["type"] == "value_error" and not loc:  # a relation between sections names its keys
            lines.append(f"  {err['msg'].removeprefix('Value error, ')}")
            continue
        path = ".".join(str(p) for p in loc) or "(top level)"
        u, rng = _field_meta(model, loc)
        parts = [f"  {path}"]
        if err["type"] == "extra_forbidden":
            parts.append("is not a known key")
        else:
            if "input" in err and not isinstance(err["input"], dict):
                parts.append(f"= {err['input']!r}")
            parts.append(f": {err['msg']}")
            if u:
                parts.append(f"(unit: {u})")
            if rng:
                parts.append(f"(allowed: {rng})")
        lines.append(" ".join(parts))
    return "\n".join(lines)


def load_config(path: str | Path | None) -> StationConfig:
    """Load and validate a TOML config; ``None`` gives the defaults."""
    if path is None:
        return StationConfig()
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config file ({exc.strerror})") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: config file is not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    return config_from_dict(data, source=str(p))


def config_from_dict(data: dict[str, Any], source: str = "<config>") -> StationConfig:
    """Validate a parsed config mapping."""
    try:
        return StationConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source)) from None


def apply_calibration(cfg: StationConfig, state_dir: str | Path | None = None) -> StationConfig:
    """``cfg`` with the newest rig, plane and scale calibrations folded in (validated like the TOML).

    Calibration wins over the file's values for the keys it measures (`calibration_updates`).  A
    station without calibration files runs on its configuration alone.
    """
    sd = Path(state_dir) if state_dir is not None else Path(cfg.station.state_dir)
    data = cfg.model_dump()
    updates, applied = calibration_updates(sd)
    if not applied:
        return cfg
    for section, values in updates.items():
        data[section].update(values)
    out = config_from_dict(data, source=f"calibration in {calibration_dir(sd)}")
    _calibration_log.info("calibration applied", files=applied)
    return out


def measure_settings(cfg: StationConfig) -> MeasureSettings:
    """The sections the measurement pipeline reads, for `edge.vision.pipeline.measure_capture`."""
    return MeasureSettings(vision=cfg.vision, rig=cfg.rig)


def fieldbus_settings(cfg: StationConfig) -> FieldbusSettings:
    """The sections the fieldbus endpoints read, for `edge.fieldbus.factory.build_hub`."""
    return FieldbusSettings(
        modbus=cfg.modbus,
        opcua=cfg.opcua,
        gpio=cfg.gpio,
        station_name=cfg.station.name,
        state_dir=Path(cfg.station.state_dir),
        journal_path=Path(cfg.station.state_dir) / cfg.journal.file,
    )


def toml_value(v: Any) -> str:
    """``v`` (a config value: bool, number, string, list or table) as a TOML value."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


def _field_comment(info: Any) -> list[str]:
    parts = []
    if info.description:
        parts.append(str(info.description))
    extra = info.json_schema_extra if isinstance(info.json_schema_extra, dict) else {}
    if extra.get("unit"):
        parts.append(f"unit: {extra['unit']}")
    lo = hi = None
    for m in info.metadata:
        for attr in ("ge", "gt"):
            if getattr(m, attr, None) is not None:
                lo = f"{'≥' if attr == 'ge' else '>'} {getattr(m, attr)}"
        for attr in ("le", "lt"):
            if getattr(m, attr, None) is not None:
                hi = f"{'≤' if attr == 'le' else '<'} {getattr(m, attr)}"
    if lo or hi:
        parts.append("allowed: " + ", ".join(p for p in (lo, hi) if p))
    ann = getattr(info.annotation, "__args__", None)
    if ann and all(isinstance(a, str) for a in ann):
        parts.append("one of: " + ", ".join(ann))
    return [f"# {'; '.join(parts)}"] if parts else []


def _example_section(model: BaseModel, path: str, out: list[str]) -> None:
    scalars: list[str] = []
    nested: list[tuple[str, BaseModel]] = []
    for name, info in type(model).model_fields.items():
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            nested.append((name, value))
            continue
        scalars.extend(_field_comment(info))
        dumped = model.model_dump(mode="json", include={name})[name]
        if dumped is None:
            scalars.append(f"# {name} =   (unset by default)")
        elif isinstance(dumped, list) and dumped and isinstance(dumped[0], dict):
            scalars.append(f"# {name}: a list of tables, e.g. [[{path}.{name}]]; none by default")
        else:
            scalars.append(f"{name} = {toml_value(dumped)}")
    if scalars:
        out.append(f"\n[{path}]")
        out.extend(scalars)
    for name, sub in nested:
        _example_section(sub, f"{path}.{name}", out)


def example_toml() -> str:
    """Every key of the station config with its default, unit and allowed range, as TOML."""
    lines = [
        "# edge station configuration: every key with its default.",
        "# Generated by `edge config example`; a test fails when this file and the code disagree.",
        "# Validate your copy with `edge config check FILE`.",
    ]
    cfg = StationConfig()
    for name in StationConfig.model_fields:
        _example_section(getattr(cfg, name), name, lines)
    return "\n".join(lines) + "\n"
