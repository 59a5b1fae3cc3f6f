"""The `[camera]` config section: which depth camera the controller opens, and its options.

``driver`` picks the back-end by name: ``realsense`` (the D435i on the rig, the ``edge[realsense]``
extra) or ``replay`` (recorded edge-capture/1 directories played back as if the camera saw them:
commissioning the PLC handshake, SCADA and the journal before the camera is mounted, or replaying a
bag that measured badly).  The simulated station (`edge run --sim`) always uses its own simulated
camera, whatever this section says.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from edge.config_base import Section, unit

CameraDriver = Literal["realsense", "replay"]
Preset = Literal["default", "hand", "high_accuracy", "high_density", "medium_density"]


class RealSenseSection(Section):
    """The Intel RealSense D4xx driver (pyrealsense2)."""

    serial: str = Field("", description='Camera serial number; "" takes the first camera found')
    preset: Preset = Field("hand", description="D400 visual preset; hand is Intel's close-range preset")
    depth_units_m: float = Field(
        0.0001, gt=0, le=0.01, json_schema_extra=unit("m"), description="Depth step the camera reports"
    )
    warmup_frames: int = Field(10, ge=0, le=300, description="Frames dropped after start (auto-exposure)")
    frame_timeout_s: float = Field(
        1.0,
        gt=0,
        le=30,
        json_schema_extra=unit("s"),
        description="A frame later than this restarts the stream",
    )
    reconnect_attempts: int = Field(3, ge=0, le=100, description="Stream restarts before a grab fails")
    reconnect_delay_s: float = Field(1.0, ge=0, le=60, json_schema_extra=unit("s"))


class ReplaySection(Section):
    """Recorded captures played back as the camera."""

    captures: str = Field(
        "", description="An edge-capture/1 directory, or a directory of them (played in name order)"
    )
    loop: bool = Field(True, description="Start again from the first capture after the last")
    max_angle_gap_deg: float = Field(
        2.0,
        gt=0,
        le=30,
        json_schema_extra=unit("deg"),
        description="A grab fails unless the capture has a view this close to the rail's angle",
    )


class CameraSection(Section):
    """The `[camera]` section."""

    driver: CameraDriver = Field("realsense", description='The back-end: "realsense" or "replay"')
    realsense: RealSenseSection = Field(default_factory=lambda: RealSenseSection.model_validate({}))
    replay: ReplaySection = Field(default_factory=lambda: ReplaySection.model_validate({}))
