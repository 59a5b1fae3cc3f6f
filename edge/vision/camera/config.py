"""The `[camera]` config section: which depth camera the controller opens, and its options.

``driver`` picks the back-end by name from `CAMERA_DRIVERS`: ``realsense`` (the D435i on the rig,
the ``edge[realsense]`` extra), ``replay`` (recorded edge-capture/1 directories played back as if
the camera saw them: commissioning the PLC handshake, SCADA and the journal before the camera is
mounted, or replaying a bag that measured badly) or ``sim`` (the simulated D435i rendering the
simulated plant's belt; whoever opens it injects that plant's scene and clock).  The simulated
station (`edge run --sim`) always uses the simulated camera, whatever this section says.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from pydantic import Field

from edge.config_base import Section, unit
from edge.registry import by_name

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

    def driver_options(self, *, angle_deg: Callable[[], float]) -> dict[str, Any]:
        """`open_realsense`'s keyword options (the camera does not need the rail's angle)."""
        return {
            "serial": self.serial or None,
            "preset": self.preset,
            "depth_units_m": self.depth_units_m,
            "warmup_frames": self.warmup_frames,
            "frame_timeout_s": self.frame_timeout_s,
            "reconnect_attempts": self.reconnect_attempts,
            "reconnect_delay_s": self.reconnect_delay_s,
        }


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

    def driver_options(self, *, angle_deg: Callable[[], float]) -> dict[str, Any]:
        """`open_replay`'s keyword options: the captures, and where the rail is now."""
        return {
            "captures": self.captures,
            "angle_deg": angle_deg,
            "loop": self.loop,
            "max_angle_gap_deg": self.max_angle_gap_deg,
        }


@dataclass(frozen=True)
class CameraDriverSpec:
    """One camera driver: its config name, its opener, and the ``[camera]`` sub-table it reads."""

    name: str
    """What ``[camera] driver`` says."""
    opener: str
    """``"module:function"`` of its async opener (keyword options in, an open `DepthCamera` out),
    imported only when the driver is chosen."""
    section: str | None
    """Its sub-table under ``[camera]`` (a `CameraSection` field whose ``driver_options`` give the
    opener's options), or None: the opener gets only ``angle_deg`` and what the caller injects."""


CAMERA_DRIVERS: dict[str, CameraDriverSpec] = by_name(
    CameraDriverSpec("realsense", "edge.vision.camera.realsense:open_realsense", "realsense"),
    CameraDriverSpec("replay", "edge.vision.camera.replay:open_replay", "replay"),
    CameraDriverSpec("sim", "edge.vision.camera.sim:open_sim_camera", None),
    what="camera driver",
)
"""Every camera driver ``[camera] driver`` may name."""

if TYPE_CHECKING:
    CameraDriver = str
else:  # the registry's names, validated (and listed in the example config) by pydantic
    CameraDriver = Literal[tuple(CAMERA_DRIVERS)]


class CameraSection(Section):
    """The `[camera]` section."""

    driver: CameraDriver = Field("realsense", description='The back-end: "realsense", "replay" or "sim"')
    realsense: RealSenseSection = Field(default_factory=lambda: RealSenseSection.model_validate({}))
    replay: ReplaySection = Field(default_factory=lambda: ReplaySection.model_validate({}))

    def driver_options(self, *, angle_deg: Callable[[], float]) -> dict[str, Any]:
        """The chosen driver's keyword options from its sub-table (``angle_deg``: where the rail is now)."""
        spec = CAMERA_DRIVERS[self.driver]
        if spec.section is None:
            return {"angle_deg": angle_deg}
        section: RealSenseSection | ReplaySection = getattr(self, spec.section)
        return section.driver_options(angle_deg=angle_deg)
