"""deploy/plc/FB_Dimensioner.st in Python, kept line for line beside the Structured Text so the
tests run the block's own logic against the station (tests/fieldbus/test_plc_block.py checks that
both assign the same variables in the same order).  `TON` is IEC 61131-3's on-delay timer, on an
injected PLC clock."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass
class TON:
    """On-delay timer: Q once IN has been TRUE for PT seconds; IN = FALSE resets it."""

    now: Callable[[], float]
    Q: bool = False
    _start: float | None = None

    def __call__(self, IN: bool, PT: float) -> None:
        if not IN:
            self._start, self.Q = None, False
            return
        if self._start is None:
            self._start = self.now()
        self.Q = self.now() - self._start >= PT


def SHL(value: int, n: int) -> int:
    return (value << n) & 0xFFFFFFFF


@dataclass
class FB_Dimensioner:
    now: Callable[[], float]
    # VAR_INPUT
    aResult: list[int] = field(default_factory=lambda: [0] * 40)
    xReadDone: bool = False
    xReadError: bool = False
    xWordSwap: bool = False
    tHeartbeatTimeout: float = 3.0
    # VAR_OUTPUT
    xNewResult: bool = False
    uiSequence: int = 0
    uiStatus: int = 0
    uiReason: int = 0
    rLength_mm: float = 0.0
    rWidth_mm: float = 0.0
    rHeight_mm: float = 0.0
    udiTrackingId: int = 0
    udiResultTime: int = 0
    xClockUnsynced: bool = False
    xWriteAck: bool = False
    uiAckSequence: int = 0
    uiRepeats: int = 0
    xHeartbeatFault: bool = False
    uiState: int = 0
    uiFaultCode: int = 0
    # VAR
    uiLastSequence: int = 0
    uiLastHeartbeat: int = 0
    xHeartbeatSeen: bool = False
    tonHeartbeat: TON = field(init=False)
    wHigh: int = 0
    wLow: int = 0

    def __post_init__(self) -> None:
        self.tonHeartbeat = TON(self.now)

    def __call__(self) -> None:
        aResult = self.aResult
        self.xNewResult = False
        self.xWriteAck = False

        if self.xReadDone and not self.xReadError:
            self.uiState = aResult[1]
            self.uiFaultCode = aResult[4]
            if not self.xHeartbeatSeen or aResult[0] != self.uiLastHeartbeat:
                self.uiLastHeartbeat = aResult[0]
                self.xHeartbeatSeen = True
                self.tonHeartbeat(IN=False, PT=self.tHeartbeatTimeout)  # restart the timeout
            if (aResult[3] & 0x0004) != 0:  # status bit 2: result valid
                if aResult[5] == self.uiLastSequence:
                    self.uiRepeats = self.uiRepeats + 1
                else:
                    self.uiSequence = aResult[5]
                    self.uiStatus = aResult[6]
                    self.uiReason = aResult[7]
                    self.rLength_mm = aResult[8] / 10.0
                    self.rWidth_mm = aResult[9] / 10.0
                    self.rHeight_mm = aResult[10] / 10.0
                    if self.xWordSwap:
                        self.wHigh = aResult[28]
                        self.wLow = aResult[27]
                    else:
                        self.wHigh = aResult[27]
                        self.wLow = aResult[28]
                    self.udiTrackingId = SHL(self.wHigh, 16) | self.wLow
                    if self.xWordSwap:
                        self.wHigh = aResult[30]
                        self.wLow = aResult[29]
                    else:
                        self.wHigh = aResult[29]
                        self.wLow = aResult[30]
                    self.udiResultTime = SHL(self.wHigh, 16) | self.wLow
                    self.xClockUnsynced = (aResult[31] & 0x0003) != 0  # unsynced, or not known
                    self.uiLastSequence = self.uiSequence
                    self.xNewResult = True
                self.uiAckSequence = aResult[5]
                self.xWriteAck = True

        self.tonHeartbeat(IN=True, PT=self.tHeartbeatTimeout)
        self.xHeartbeatFault = self.tonHeartbeat.Q
