"""Pin names mapped with gpiozero's own header table, and the one-owner-per-pin rule."""

from __future__ import annotations

import pytest

from edge.gpio.base import bcm_pin, check_one_owner

_BOARD_TO_BCM = {
    3: 2, 5: 3, 7: 4, 8: 14, 10: 15, 11: 17, 12: 18, 13: 27, 15: 22, 16: 23, 18: 24, 19: 10, 21: 9,
    22: 25, 23: 11, 24: 8, 26: 7, 27: 0, 28: 1, 29: 5, 31: 6, 32: 12, 33: 13, 35: 19, 36: 16, 37: 26,
    38: 20, 40: 21,
}  # fmt: skip
"""The header as the station's config module wrote it out by hand before gpiozero's table replaced it."""


@pytest.mark.parametrize("board", range(1, 41))
def test_header_positions_map_as_the_old_table_did(board: int) -> None:
    expected = f"GPIO{_BOARD_TO_BCM[board]}" if board in _BOARD_TO_BCM else f"BOARD{board}"
    assert bcm_pin(f"BOARD{board}") == expected
    assert bcm_pin(f"J8:{board}") == (expected if board in _BOARD_TO_BCM else f"J8:{board}")


@pytest.mark.parametrize(
    ("pin", "spelling"),
    [
        (17, "GPIO17"),
        ("17", "GPIO17"),
        ("gpio17", "GPIO17"),
        ("BCM17", "GPIO17"),
        ("BCM017", "GPIO17"),
        ("board11", "GPIO17"),
        ("J8:011", "GPIO17"),
        (" GPIO4 ", "GPIO4"),
        ("GPIO99", "GPIO99"),  # no such pin: still one spelling, gpiozero refuses it when opened
        (99, "GPIO99"),
        ("FOO", "FOO"),  # compared as written
    ],
)
def test_every_spelling_of_a_pin_is_one_name(pin: int | str, spelling: str) -> None:
    assert bcm_pin(pin) == spelling


def test_two_keys_on_one_wire_are_named() -> None:
    check_one_owner([("gpio.arrival", "GPIO17"), ("gpio.guard", "GPIO22")])
    with pytest.raises(
        ValueError, match=r"pin 'BOARD11' is used by both gpio.arrival and safety.guard_closed"
    ):
        check_one_owner([("gpio.arrival", "GPIO17"), ("safety.guard_closed", "BOARD11")])
