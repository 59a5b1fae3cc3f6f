"""``--faults`` parsing: strict, and every error names the bad item."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from typer.testing import CliRunner

from edge.cli import app
from edge.clock import VirtualClock
from edge.controller.fault_plan import FaultName, FaultSpecError, parse_faults, random_faults


def test_a_good_spec_maps_bags_to_faults() -> None:
    plan = parse_faults("estop@2, camera-timeout@3,bad-frame@3", bags=5)
    assert plan.at(2) == {FaultName.ESTOP}
    assert plan.at(3) == {FaultName.CAMERA_TIMEOUT, FaultName.BAD_FRAME}
    assert plan.at(1) == frozenset()
    assert not parse_faults(None) and not parse_faults("  ")


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("estop", "--faults item 'estop': expected NAME@BAG, e.g. estop@3"),
        (
            "fire@2",
            "--faults item 'fire@2': unknown fault 'fire' "
            "(known: plc-disconnect, estop, camera-timeout, stall, bad-frame)",
        ),
        ("stall@two", "--faults item 'stall@two': bag 'two' is not a whole number"),
        ("stall@0", "--faults item 'stall@0': bag numbers start at 1"),
        ("stall@9", "--faults item 'stall@9': bag 9 is beyond --bags 5"),
        ("estop@1,,stall@2", "empty item"),
    ],
)
def test_a_bad_item_is_named(spec: str, message: str) -> None:
    with pytest.raises(FaultSpecError) as info:
        parse_faults(spec, bags=5)
    assert message in str(info.value)


def test_random_plans_are_reproducible() -> None:
    a, b = random_faults(200, 0.1, seed=3), random_faults(200, 0.1, seed=3)
    assert a == b and 5 <= len(a.by_bag) <= 40
    assert random_faults(50, 0.0, seed=1).by_bag == {}


def test_edge_run_refuses_a_bad_spec_before_starting_anything() -> None:
    res = CliRunner().invoke(app, ["run", "--sim", "--bags", "3", "--faults", "estop@2,meteor@3"])
    assert res.exit_code == 2
    assert "error: --faults item 'meteor@3': unknown fault 'meteor'" in res.output
    assert "Traceback" not in res.output


@pytest.mark.parametrize("damage", ["missing model", "damaged NCHWc graph"])
def test_edge_run_sim_with_a_bad_model_names_the_file_and_starts_nothing(tmp_path: Path, damage: str) -> None:
    from edge.vision.detector.infer import default_model_path, nchwc_path

    model = tmp_path / "mine.onnx"
    settings = f'model_path = "{model}"'
    bad = model
    message = "detector model file not found"
    if damage == "damaged NCHWc graph":
        model.write_bytes(default_model_path().read_bytes())  # the plain file, beside a broken NCHWc one
        bad = nchwc_path(model)
        bad.write_bytes(b"not an ONNX file")
        settings += '\ngraph = "nchwc"'
        message = "not a loadable ONNX model"
    toml = tmp_path / "edge.toml"
    toml.write_text(f'[vision]\nroi = "detector"\n[vision.detector]\n{settings}\n')
    state = tmp_path / "state"
    res = CliRunner().invoke(
        app, ["run", "--sim", "--bags", "1", "--config", str(toml), "--state-dir", str(state)]
    )
    assert res.exit_code == 2
    assert f"error: {bad}: {message}" in res.output
    assert "Traceback" not in res.output
    assert not state.exists(), "nothing was started"


@pytest.mark.anyio
async def test_a_held_virtual_clock_does_not_advance() -> None:
    clock = VirtualClock()
    woke: list[float] = []

    async def sleeper() -> None:
        await clock.sleep(5.0)
        woke.append(clock.now())

    with clock.hold():
        task = asyncio.ensure_future(sleeper())
        await asyncio.sleep(0.02)  # real time passes; virtual time must not
        assert woke == [] and clock.now() == 0.0
    await asyncio.wait_for(task, 1.0)
    assert woke == [5.0]
