"""Modbus Read Device Identification (FC43 / MEI type 14), pure: the objects and the answer.

Basic (VendorName, ProductCode, MajorMinorRevision) and regular (ProductName, ModelName)
objects, from the package's name and version; stream access (read codes 1..3) and individual access
(read code 4), so the conformity level is 0x82.  Every object fits one response, so "more follows"
is always 0.
"""

from __future__ import annotations

import struct

import edge
from edge.fieldbus.registers import ExceptionCode, ModbusRefusal

MEI_READ_DEVICE_ID = 0x0E
CONFORMITY_REGULAR_INDIVIDUAL = 0x82

#: object id -> value; ids 0..2 are the basic category, 3..5 the regular one (3, VendorUrl, is left
#: out: the project publishes no URL).
DEVICE_OBJECTS: dict[int, str] = {
    0x00: "edge-bagdim",
    0x01: "edge-bagdim",
    0x02: edge.__version__,
    0x04: "Grain-bag dimensioning station",
    0x05: "edge-bagdim station",
}
_CATEGORY_LAST = {1: 0x02, 2: 0x05, 3: 0x05}  # read code -> last object of its stream (no extended ones)


def read_device_identification(pdu: bytes) -> bytes:
    """The response PDU to an FC43 request; a `ModbusRefusal` for what it cannot answer."""
    if len(pdu) < 2 or pdu[1] != MEI_READ_DEVICE_ID:
        mei = pdu[1] if len(pdu) > 1 else None
        raise ModbusRefusal(ExceptionCode.ILLEGAL_FUNCTION, f"MEI type {mei} is not supported (only 14)")
    if len(pdu) != 4:
        raise ModbusRefusal(ExceptionCode.ILLEGAL_DATA_VALUE, f"FC43/14 request is {len(pdu)} bytes, not 4")
    read_code, object_id = pdu[2], pdu[3]
    if read_code == 4:
        if object_id not in DEVICE_OBJECTS:
            raise ModbusRefusal(ExceptionCode.ILLEGAL_DATA_ADDRESS, f"device object {object_id} not offered")
        ids = [object_id]
    elif read_code in _CATEGORY_LAST:
        last = _CATEGORY_LAST[read_code]
        # An object id outside the stream restarts it at 0, as the specification asks.
        start = object_id if object_id <= last else 0
        ids = [i for i in range(start, last + 1) if i in DEVICE_OBJECTS]
    else:
        raise ModbusRefusal(ExceptionCode.ILLEGAL_DATA_VALUE, f"read device id code {read_code} is not 1..4")
    body = b"".join(struct.pack(">BB", i, len(v := DEVICE_OBJECTS[i].encode("ascii"))) + v for i in ids)
    conformity = CONFORMITY_REGULAR_INDIVIDUAL
    head = struct.pack(">BBBBBBB", 0x2B, MEI_READ_DEVICE_ID, read_code, conformity, 0, 0, len(ids))
    return head + body
