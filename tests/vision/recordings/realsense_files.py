"""RealSense recordings made in the test: a rosbag2 .db3 by the SDK's own recorder, a ROS1 .bag by rosbags.

The .db3 is what pyrealsense2 2.59 writes when it records a (software) device.  The ROS1 .bag follows
librealsense's rosbag format version 3 (src/media/readme.md: /file_version, /device_0/info,
/device_0/sensor_0/info, .../Depth_0/info, .../info/camera_info, .../image/data, .../image/metadata,
the Depth_Units option), which the RealSense Viewer wrote before the SDK moved to rosbag2.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from edge.vision.capture import Intrinsics

FRAME_GAP_S = 1.0 / 30.0  # frames are recorded as a camera sends them; playback keeps the spacing


def to_units(depth_m: NDArray[np.float32], units_m: float) -> NDArray[np.uint16]:
    """Depth in metres as the camera's uint16 units (0 stays 0: no data)."""
    return np.round(np.asarray(depth_m, np.float64) / units_m).astype(np.uint16)


def _rs_intrinsics(rs: Any, intr: Intrinsics) -> Any:
    out = rs.intrinsics()
    out.width, out.height = intr.width, intr.height
    out.fx, out.fy, out.ppx, out.ppy = intr.fx, intr.fy, intr.cx, intr.cy
    out.model = rs.distortion.brown_conrady
    out.coeffs = [0.0] * 5
    return out


def record_db3(
    path: Path,
    frames: Sequence[NDArray[Any]],
    intr: Intrinsics,
    *,
    units_m: float = 0.0001,
    stream: str = "depth",
    fps: int = 30,
) -> Path:
    """Record ``frames`` (uint16 depth, or H×W×3 uint8 for ``stream="color"``) with a software device."""
    import pyrealsense2 as rs

    device = rs.software_device()
    sensor = device.add_sensor("Stereo Module" if stream == "depth" else "RGB Camera")
    vs = rs.video_stream()
    vs.type = getattr(rs.stream, stream)
    vs.index, vs.uid = 0, 0
    vs.width, vs.height, vs.fps = intr.width, intr.height, fps
    vs.bpp = 2 if stream == "depth" else 3
    vs.fmt = rs.format.z16 if stream == "depth" else rs.format.rgb8
    vs.intrinsics = _rs_intrinsics(rs, intr)
    profile = sensor.add_video_stream(vs)
    if stream == "depth":
        sensor.add_read_only_option(rs.option.depth_units, units_m)
    recorder = rs.recorder(str(path), device)
    queue = rs.frame_queue(10)
    sensor.open(profile)
    sensor.start(queue)
    for i, pixels in enumerate(frames):
        f = rs.software_video_frame()
        f.pixels = np.ascontiguousarray(pixels)
        f.stride = intr.width * vs.bpp
        f.bpp = vs.bpp
        f.timestamp = 1000.0 + i * 1000.0 / fps
        f.domain = rs.timestamp_domain.hardware_clock
        f.frame_number = i
        f.profile = profile.as_video_stream_profile()
        sensor.on_video_frame(f)
        time.sleep(FRAME_GAP_S)
    sensor.stop()
    sensor.close()
    del recorder  # closes the file
    return path


def write_ros1_bag(
    path: Path, frames: Sequence[NDArray[np.uint16]], intr: Intrinsics, *, units_m: float = 0.0001
) -> Path:
    """A ROS1 RealSense bag (file format 3) of one depth stream, as the RealSense Viewer wrote them."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    # librealsense's own message; its MD5 (311d7e24…) is what the SDK's reader checks.
    store.register(
        get_types_from_msg(
            "uint32 fps\nstring encoding\nbool is_recommended\n", "realsense_msgs/msg/StreamInfo"
        )
    )
    t = store.types
    stamp0 = t["builtin_interfaces/msg/Time"](sec=0, nanosec=0)
    stream = "/device_0/sensor_0/Depth_0"
    connections: dict[str, Any] = {}
    path.unlink(missing_ok=True)
    with Writer(path) as bag:

        def put(topic: str, msgtype: str, msg: Any, t_ns: int = 1) -> None:
            # The device description is at the first valid bag time (1 ns); ROS1 refuses 0.
            if topic not in connections:
                connections[topic] = bag.add_connection(topic, msgtype, typestore=store)
            bag.write(connections[topic], t_ns, store.serialize_ros1(msg, msgtype))

        def key_value(key: str, value: str) -> Any:
            return t["diagnostic_msgs/msg/KeyValue"](key=key, value=value)

        put("/file_version", "std_msgs/msg/UInt32", t["std_msgs/msg/UInt32"](data=3))
        for key, value in (("Name", "Intel RealSense D435I"), ("Serial Number", "000000000000")):
            put("/device_0/info", "diagnostic_msgs/msg/KeyValue", key_value(key, value))
        put("/device_0/sensor_0/info", "diagnostic_msgs/msg/KeyValue", key_value("Name", "Stereo Module"))
        option = "/device_0/sensor_0/option/Depth_Units"
        put(f"{option}/value", "std_msgs/msg/Float32", t["std_msgs/msg/Float32"](data=units_m))
        put(f"{option}/description", "std_msgs/msg/String", t["std_msgs/msg/String"](data="Depth units"))
        info = t["realsense_msgs/msg/StreamInfo"](fps=30, encoding="mono16", is_recommended=True)
        put(f"{stream}/info", "realsense_msgs/msg/StreamInfo", info)
        camera_info = t["sensor_msgs/msg/CameraInfo"](
            header=t["std_msgs/msg/Header"](seq=0, stamp=stamp0, frame_id=""),
            height=intr.height,
            width=intr.width,
            distortion_model="Brown Conrady",
            D=np.zeros(5),
            K=np.array([intr.fx, 0, intr.cx, 0, intr.fy, intr.cy, 0, 0, 1], np.float64),
            R=np.eye(3).ravel(),
            P=np.array([intr.fx, 0, intr.cx, 0, 0, intr.fy, intr.cy, 0, 0, 0, 1, 0], np.float64),
            binning_x=0,
            binning_y=0,
            roi=t["sensor_msgs/msg/RegionOfInterest"](
                x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
            ),
        )
        put(f"{stream}/info/camera_info", "sensor_msgs/msg/CameraInfo", camera_info)
        for i, pixels in enumerate(frames):
            t_ns = 1_000_000_000 + i * 33_333_333
            stamp = t["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9)
            image = t["sensor_msgs/msg/Image"](
                header=t["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id="0"),
                height=intr.height,
                width=intr.width,
                encoding="mono16",  # librealsense's name for z16
                is_bigendian=0,
                step=intr.width * 2,
                data=np.ascontiguousarray(pixels, "<u2").view(np.uint8).ravel(),
            )
            put(f"{stream}/image/data", "sensor_msgs/msg/Image", image, t_ns)
            put(
                f"{stream}/image/metadata",
                "diagnostic_msgs/msg/KeyValue",
                key_value("timestamp_domain", "Hardware Clock"),
                t_ns,
            )
    return path
