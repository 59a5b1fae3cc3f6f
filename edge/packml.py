"""PackML (ISA-TR88.00.02) numbering, PackTags style: the numbers the PLC and SCADA see.

This module holds the enumerations every room shares; the pure state machine that moves between the
states is built on them (see the machine section below, once it lands).
"""

from __future__ import annotations

from enum import IntEnum


class State(IntEnum):
    """PackTags StateCurrent."""

    CLEARING = 1
    STOPPED = 2
    STARTING = 3
    IDLE = 4
    SUSPENDED = 5
    EXECUTE = 6
    STOPPING = 7
    ABORTING = 8
    ABORTED = 9
    HOLDING = 10
    HELD = 11
    UNHOLDING = 12
    SUSPENDING = 13
    UNSUSPENDING = 14
    RESETTING = 15
    COMPLETING = 16
    COMPLETE = 17


class Command(IntEnum):
    """PackTags CntrlCmd."""

    RESET = 1
    START = 2
    STOP = 3
    HOLD = 4
    UNHOLD = 5
    SUSPEND = 6
    UNSUSPEND = 7
    ABORT = 8
    CLEAR = 9


class UnitMode(IntEnum):
    """PackTags UnitMode (the three this station uses)."""

    PRODUCTION = 1
    MAINTENANCE = 2
    MANUAL = 3
