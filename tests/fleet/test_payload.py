"""The Sparkplug B payload codec: Tahu's wire format, round trips, and clear errors for bad bytes."""

from __future__ import annotations

import pytest

from edge.fleet.payload import DataType, Metric, Payload, PayloadError, decode, encode


def test_the_wire_bytes_are_tahus_field_numbers() -> None:
    # Written by hand from sparkplug_b.proto: Payload.timestamp=1 (varint), metrics=2, seq=3;
    # Metric.name=1, alias=2, datatype=4, long_value=11.
    p = Payload(5, [Metric("bdSeq", DataType.UINT64, 3, alias=1)], seq=0)
    assert encode(p) == bytes.fromhex("0805120d0a05") + b"bdSeq" + bytes.fromhex("1001200858031800")


@pytest.mark.parametrize(
    ("datatype", "value"),
    [
        (DataType.INT8, -128),
        (DataType.INT16, -2),
        (DataType.INT32, -5),
        (DataType.INT64, -(1 << 63)),
        (DataType.UINT8, 255),
        (DataType.UINT32, 0xFFFFFFFF),
        (DataType.UINT64, (1 << 64) - 1),
        (DataType.DOUBLE, 612.25),
        (DataType.FLOAT, 1.5),
        (DataType.BOOLEAN, True),
        (DataType.STRING, "Bag/Ω"),
        (DataType.DATETIME, 1_766_000_000_000),
        (DataType.BYTES, b"\x00\x01"),
        (DataType.DOUBLE, None),
    ],
)
def test_every_used_type_round_trips(datatype: DataType, value: object) -> None:
    m = Metric("m", datatype, value, alias=7, timestamp_ms=9, is_historical=True)  # type: ignore[arg-type]
    assert decode(encode(Payload(1, [m], seq=255))) == Payload(1, [m], seq=255)


def test_properties_carry_the_engineering_unit() -> None:
    m = Metric("Bag/Length", DataType.DOUBLE, 1.0, alias=34, properties={"engUnit": (DataType.STRING, "mm")})
    assert decode(encode(Payload(1, [m]))).metrics[0].properties == {"engUnit": (DataType.STRING, "mm")}


@pytest.mark.parametrize(
    ("metric", "message"),
    [
        (Metric("x", DataType.INT8, 128), "x: 128 does not fit INT8"),
        (Metric("x", DataType.UINT16, -1), "x: -1 does not fit UINT16"),
        (Metric("x", DataType.DOUBLE, float("nan")), "x: nan is not a finite number"),
        (Metric("x", DataType.BOOLEAN, 1), "x: 1 is not a boolean"),
        (Metric("x", DataType.STRING, 5), "x: 5 is not a string"),
        (Metric(None, DataType.INT32, "five", alias=4), "alias 4: invalid literal"),
    ],
)
def test_a_value_that_does_not_fit_its_type_is_refused_by_name(metric: Metric, message: str) -> None:
    with pytest.raises(PayloadError, match=message):
        encode(Payload(1, [metric]))


def test_seq_outside_0_255_is_refused() -> None:
    with pytest.raises(PayloadError, match=r"seq 256 is not 0\.\.255"):
        encode(Payload(1, [], seq=256))


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\xff\xff\xff", "not a Sparkplug B payload \\(3 bytes\\)"),
        (b"", "no timestamp"),
        (b'{"online": true}', "not a Sparkplug B payload"),
        (
            encode(Payload(1, [Metric("x", DataType.INT32, 1)])).replace(b"\x20\x03", b"\x20\x63"),
            "unknown data type 99",
        ),
    ],
)
def test_bytes_that_are_not_a_payload_get_a_clear_error(data: bytes, message: str) -> None:
    with pytest.raises(PayloadError, match=message):
        decode(data)
