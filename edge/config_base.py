"""Building blocks for config sections, kept apart so subsystem sections import no root config."""

from __future__ import annotations

from typing import Any, Self

from pydantic import BaseModel, ConfigDict, model_validator

#: Key pairs that bound one range of a quantity (both keys carry a `unit`): ``min_x``/``max_x`` (and
#: ``soft_min_x``/``soft_max_x``), where the low end must be below the high; ``x_initial_s``/``x_max_s``
#: (backoffs), where it must not exceed it.  (``limit_min_pin``/``limit_max_pin`` name two pins, not a
#: range: they have no unit.)
ORDERED_PAIRS: tuple[tuple[str, str, bool], ...] = (("min", "max", True), ("initial", "max", False))


def unit(u: str) -> dict[str, Any]:
    """Field metadata carrying a physical unit, shown in error messages and in the example config."""
    return {"unit": u}


def ordered_pairs(model: type[BaseModel]) -> list[tuple[str, str, bool]]:
    """Every (low key, high key, strict) pair among ``model``'s fields, by the `ORDERED_PAIRS` rule."""
    names = list(model.model_fields)
    out = []
    for name in names:
        parts = name.split("_")
        for low, high, strict in ORDERED_PAIRS:
            for i, part in enumerate(parts):
                if part == low:
                    partner = "_".join([*parts[:i], high, *parts[i + 1 :]])
                    if partner in model.model_fields and _unit_of(model, name) and _unit_of(model, partner):
                        out.append((name, partner, strict))
    return out


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def _unit_of(model: type[BaseModel], key: str) -> str:
    extra = model.model_fields[key].json_schema_extra
    u = extra.get("unit") if isinstance(extra, dict) else None
    return f" {u}" if isinstance(u, str) else ""


class Section(BaseModel):
    """Base of every config section: unknown keys are errors, not silently ignored, and every range
    given as a pair of keys (`ORDERED_PAIRS`) must be a range."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    @model_validator(mode="after")
    def _ranges_are_ordered(self) -> Self:
        model = type(self)
        wrong = []
        for low, high, strict in ordered_pairs(model):
            lo, hi = _number(getattr(self, low)), _number(getattr(self, high))
            if lo is None or hi is None or (lo < hi if strict else lo <= hi):
                continue
            rule = "must be below" if strict else "must not exceed"
            wrong.append(f"{low} {lo:g}{_unit_of(model, low)} {rule} {high} {hi:g}{_unit_of(model, high)}")
        if wrong:
            raise ValueError("\n".join(wrong))  # one line each in `edge.config.format_validation_error`
        return self
