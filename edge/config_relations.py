"""Relations between config keys of different sections: a config that breaks one can only fail at
run time (every bag rejected, a permissive that never holds, two servers on one port), so
`edge config check` refuses it, naming both keys and why.

Ranges within one section (``min_x``/``max_x``) are checked by `edge.config_base.Section`; relations
within one section by that section's own validator.  This module takes the sections, not the root
config, so it imports no `StationConfig`.
"""

from __future__ import annotations

import ipaddress
import math

from edge.fieldbus.config import ModbusSection, OpcUaSection
from edge.motion.config import MotionSection
from edge.safety.config import HeartbeatSource, SafetySection, SignalSource
from edge.vision.config import RigSection, VisionSection

SAFETY_SIGNALS = ("estop_healthy", "guard_closed", "conveyor_stopped", "plc_heartbeat_fresh")


def vision_relations(vision: VisionSection) -> list[str]:
    """A bag the limits accept must be one the station can see and segment."""
    lim, out = vision.limits, []
    floor_mm = vision.min_object_height_m * 1000.0
    if not lim.min_height_mm > floor_mm:
        out.append(
            f"vision.limits.min_height_mm {lim.min_height_mm:g} mm must be above vision.min_object_height_m "
            f"({floor_mm:g} mm): anything lower is taken for the belt"
        )
    short_mm = 2000.0 * min(vision.station_half_length_m, vision.station_half_width_m)
    if lim.max_width_mm > short_mm:
        out.append(
            f"vision.limits.max_width_mm {lim.max_width_mm:g} mm is wider than the station's short side "
            f"({short_mm:g} mm, 2 × the smaller of vision.station_half_length_m and station_half_width_m)"
        )
    diagonal_mm = 2000.0 * math.hypot(vision.station_half_length_m, vision.station_half_width_m)
    if lim.max_length_mm > diagonal_mm:
        out.append(
            f"vision.limits.max_length_mm {lim.max_length_mm:g} mm is longer than the station's diagonal "
            f"({diagonal_mm:.0f} mm, from vision.station_half_length_m and station_half_width_m)"
        )
    if not lim.min_width_mm < lim.max_length_mm:
        out.append(
            f"vision.limits.min_width_mm {lim.min_width_mm:g} mm must be below max_length_mm "
            f"{lim.max_length_mm:g} mm (a bag's width is its shorter side)"
        )
    return out


def range_relations(vision: VisionSection, rig: RigSection) -> list[str]:
    """From every rig angle, the belt under the station centre and the top of the tallest bag the limits
    accept must both lie within the camera's depth range (depth along the optical axis)."""
    out = []
    tallest_m = vision.limits.max_height_mm / 1000.0
    for angle in rig.angles_deg:
        cos = math.cos(math.radians(angle + rig.offset_for(angle)))
        belt_m = rig.radius_m + rig.axis_height_m * cos
        top_m = rig.radius_m + (rig.axis_height_m - tallest_m) * cos
        if not vision.max_range_m > belt_m:
            out.append(
                f"vision.max_range_m {vision.max_range_m:g} m does not reach the belt from rig angle "
                f"{angle:g} deg ({belt_m:.3f} m away, from rig.radius_m and rig.axis_height_m)"
            )
        if not vision.min_range_m < top_m:
            out.append(
                f"vision.min_range_m {vision.min_range_m:g} m cuts off the top of a bag of "
                f"vision.limits.max_height_mm {vision.limits.max_height_mm:g} mm seen from rig angle "
                f"{angle:g} deg ({top_m:.3f} m away)"
            )
    return out


def rig_relations(rig: RigSection, motion: MotionSection) -> list[str]:
    """Every capture angle, with its calibrated offset, within the rail's soft limits."""
    rail, out = motion.rail, []
    for angle in rig.angles_deg:
        at = angle + rig.offset_for(angle)
        if not rail.soft_min_deg <= at <= rail.soft_max_deg:
            out.append(
                f"rig.angles_deg {angle:g} deg (with its offset, {at:g} deg) is outside motion.rail's soft "
                f"limits {rail.soft_min_deg:g}..{rail.soft_max_deg:g} deg"
            )
    return out


def safety_relations(safety: SafetySection, modbus: ModbusSection, sim_plc_poll_s: float) -> list[str]:
    """A permissive's signal must be able to stay fresh: younger than its limit when it is checked."""
    out = []
    for name in SAFETY_SIGNALS:
        src = getattr(safety, name)
        if isinstance(src, SignalSource):
            limit_s, key = src.max_age_s, f"safety.{name}.max_age_s"
        elif isinstance(src, HeartbeatSource):
            limit_s, key = src.timeout_s, f"safety.{name}.timeout_s"
        else:
            continue
        if not limit_s > safety.poll_s:
            out.append(
                f"{key} {limit_s:g} s must exceed safety.poll_s {safety.poll_s:g} s (how often it is checked)"
            )
        if (
            modbus.mode == "client"
            and src.signal.startswith("plc.")
            and not limit_s > modbus.client.poll_interval_s
        ):
            out.append(
                f"{key} {limit_s:g} s must exceed modbus.client.poll_interval_s "
                f"{modbus.client.poll_interval_s:g} s (how often {src.signal} is read from the PLC)"
            )
        if src.signal.startswith("plc.") and not limit_s > sim_plc_poll_s:
            out.append(
                f"{key} {limit_s:g} s must exceed sim.plc_poll_s {sim_plc_poll_s:g} s "
                f"(how often the simulated PLC writes {src.signal})"
            )
    return out


def _same_host(a: str, b: str) -> bool:
    ia, ib = ipaddress.ip_address(a), ipaddress.ip_address(b)
    return ia == ib or ia.is_unspecified or ib.is_unspecified


def port_relations(modbus: ModbusSection, opcua: OpcUaSection, motion: MotionSection) -> list[str]:
    """No two servers on one port, and the rail's PLC axis is not the station's own Modbus server."""
    out = []
    serving = modbus.mode == "server" and modbus.port != 0
    if (
        serving
        and opcua.enabled
        and opcua.port == modbus.port
        and _same_host(modbus.bind_host, opcua.bind_host)
    ):
        out.append(
            f"modbus.port and opcua.port are both {modbus.port} on one address: give them different ports"
        )
    axis = motion.plc_axis
    loopback = _loopback(axis.host)
    if (
        serving
        and motion.driver == "plc-axis"
        and axis.port == modbus.port
        and loopback is not None
        and _same_host(modbus.bind_host, loopback)
    ):
        out.append(
            f"motion.plc_axis ({axis.host}:{axis.port}) is the station's own Modbus server "
            f"(modbus.bind_host {modbus.bind_host}, port {modbus.port}): point it at the PLC"
        )
    return out


def _loopback(host: str) -> str | None:
    """The loopback address ``host`` names (an address or ``localhost``), else None."""
    if host == "localhost":
        return "127.0.0.1"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return None
    return str(ip) if ip.is_loopback else None
