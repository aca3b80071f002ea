"""Write a TUM RGB-D sequence into a ROS bag (the test bags of tests/test_rosbag.py use its writer).

    python scripts/tum_to_bag.py TUM_DIR OUT [--ros 1|2] [--storage sqlite3|mcap] [--compressed]

ROS 1: OUT is the .bag file; ROS 2: OUT is the bag folder. Topics: /camera/rgb/image_color (rgb8,
or PNG CompressedImage with --compressed), /camera/depth_registered/image_raw (16UC1 with TUM's raw
values, 5000 per metre: run with data.depth_scale=5000, as configs/tum/tum.yaml sets; or a 16-bit
PNG), /camera/rgb/camera_info (freiburg 1/2/3 intrinsics and distortion from the folder name) and
/groundtruth (PoseStamped) when the sequence has groundtruth.txt. Header stamps are the index
files' timestamps; each message is recorded at its stamp.
"""

from __future__ import annotations

import argparse
import re
from decimal import Decimal
from pathlib import Path

import cv2
import numpy as np

from neuv_slam.datasets.tum import (
    FREIBURG_CAMERAS,
    read_tum_list,
    read_tum_trajectory,
)

COLOR_TOPIC = "/camera/rgb/image_color"
DEPTH_TOPIC = "/camera/depth_registered/image_raw"
INFO_TOPIC = "/camera/rgb/camera_info"
GT_TOPIC = "/groundtruth"


def split_stamp(t: float) -> tuple[int, int]:
    """(sec, nanosec) of a timestamp as its shortest decimal text says (exact for TUM's 6 digits)."""
    ns = Decimal(repr(float(t))) * 1_000_000_000
    return int(ns // 1_000_000_000), int(ns % 1_000_000_000)


class BagWriter:
    """rosbags' ROS 1 or ROS 2 writer with sensor_msgs / geometry_msgs messages built from arrays."""

    def __init__(self, path: Path, ros: int = 1, storage: str = "sqlite3") -> None:
        from rosbags.typesys import Stores, get_typestore

        if ros == 1:
            from rosbags.rosbag1 import Writer

            self._writer = Writer(path)
            self._store = get_typestore(Stores.ROS1_NOETIC)
            self._serialize = self._store.serialize_ros1
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
            self._writer = Writer(path, version=9, storage_plugin=plugin)
            self._store = get_typestore(Stores.ROS2_HUMBLE)
            self._serialize = self._store.serialize_cdr
        self._ros = ros
        self._connections: dict[str, object] = {}

    def __enter__(self) -> BagWriter:
        self._writer.open()
        return self

    def __exit__(self, *exc) -> None:
        self._writer.close()

    def _type(self, name: str):
        return self._store.types[name]

    def _header(self, t: float, frame_id: str = "camera_rgb_optical_frame"):
        sec, nanosec = split_stamp(t)
        stamp = self._type("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec)
        extra = {"seq": 0} if self._ros == 1 else {}
        return self._type("std_msgs/msg/Header")(stamp=stamp, frame_id=frame_id, **extra)

    def write(self, topic: str, t: float, msg) -> None:
        """msg on topic, recorded at its stamp t (seconds)."""
        msgtype = msg.__msgtype__
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=self._store
            )
        sec, nanosec = split_stamp(t)
        self._writer.write(
            self._connections[topic], sec * 10**9 + nanosec, self._serialize(msg, msgtype)
        )

    def image(self, topic: str, t: float, pixels: np.ndarray, encoding: str) -> None:
        """A raw Image: pixels (H, W[, C]) in the encoding's channel order and dtype."""
        h, w = pixels.shape[:2]
        data = np.ascontiguousarray(pixels).view(np.uint8).reshape(-1)
        msg = self._type("sensor_msgs/msg/Image")(
            header=self._header(t),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=data.size // h,
            data=data,
        )
        self.write(topic, t, msg)

    def compressed(self, topic: str, t: float, data: bytes, fmt: str) -> None:
        msg = self._type("sensor_msgs/msg/CompressedImage")(
            header=self._header(t), format=fmt, data=np.frombuffer(data, np.uint8)
        )
        self.write(topic, t, msg)

    def camera_info(self, topic: str, t: float, k: tuple, size: tuple, dist: list) -> None:
        """CameraInfo of fx fy cx cy (k), (width, height), plumb_bob coefficients dist."""
        fx, fy, cx, cy = k
        K = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64)
        P = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64)
        names = ("D", "K", "R", "P") if self._ros == 1 else ("d", "k", "r", "p")
        arrays = (np.asarray(dist, np.float64), K, np.eye(3).reshape(-1), P)
        roi = self._type("sensor_msgs/msg/RegionOfInterest")(
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        msg = self._type("sensor_msgs/msg/CameraInfo")(
            header=self._header(t),
            height=size[1],
            width=size[0],
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **dict(zip(names, arrays, strict=True)),
        )
        self.write(topic, t, msg)

    def pose(self, topic: str, t: float, xyz: np.ndarray, quat: np.ndarray) -> None:
        """A PoseStamped: translation xyz (3,) and unit quaternion qx qy qz qw (4,)."""
        point = self._type("geometry_msgs/msg/Point")(x=xyz[0], y=xyz[1], z=xyz[2])
        q = self._type("geometry_msgs/msg/Quaternion")(x=quat[0], y=quat[1], z=quat[2], w=quat[3])
        pose = self._type("geometry_msgs/msg/Pose")(position=point, orientation=q)
        msg = self._type("geometry_msgs/msg/PoseStamped")(
            header=self._header(t, "world"), pose=pose
        )
        self.write(topic, t, msg)


def _freiburg(root: Path) -> int:
    match = re.search(r"(?:freiburg|fr)([123])(?![0-9])", root.absolute().name, re.IGNORECASE)
    if match is None:
        raise SystemExit(f"error: cannot tell freiburg 1/2/3 from the folder name {root.name!r}")
    return int(match.group(1))


def write_tum_bag(root: Path, out: Path, ros: int, storage: str, compressed: bool) -> int:
    """Every image, the camera info and the ground truth of a TUM folder into a bag; messages."""
    rgb_t, rgb_names = read_tum_list(root / "rgb.txt")
    depth_t, depth_names = read_tum_list(root / "depth.txt")
    k, dist = FREIBURG_CAMERAS[_freiburg(root)]
    events = [(t, "rgb", root / n) for t, n in zip(rgb_t, rgb_names, strict=True)]
    events += [(t, "depth", root / n) for t, n in zip(depth_t, depth_names, strict=True)]
    if (root / "groundtruth.txt").is_file():
        read_tum_trajectory(root / "groundtruth.txt")  # its checks
        # The rows as written (not the matrices): the loader's quaternions are then TUM's own.
        rows = np.loadtxt(root / "groundtruth.txt", comments="#", ndmin=2)
        events += [(row[0], "gt", row[1:]) for row in rows]
    events.sort(key=lambda e: e[0])  # a bag is recorded in time order
    with BagWriter(out, ros, storage) as bag:
        for t, kind, item in events:
            if kind == "rgb":
                bgr = cv2.imread(str(item), cv2.IMREAD_COLOR)
                if compressed:
                    bag.compressed(COLOR_TOPIC, t, item.read_bytes(), "rgb8; png compressed bgr8")
                else:
                    bag.image(COLOR_TOPIC, t, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), "rgb8")
                bag.camera_info(INFO_TOPIC, t, k, (bgr.shape[1], bgr.shape[0]), dist)
            elif kind == "depth":
                if compressed:
                    bag.compressed(DEPTH_TOPIC, t, item.read_bytes(), "16UC1; png compressed")
                else:
                    bag.image(DEPTH_TOPIC, t, cv2.imread(str(item), cv2.IMREAD_UNCHANGED), "16UC1")
            elif np.isfinite(item).all():
                bag.pose(GT_TOPIC, t, item[:3], item[3:])
    return len(events)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("tum_dir", type=Path)
    parser.add_argument("out", type=Path, help="the .bag file (ROS 1) or bag folder (ROS 2)")
    parser.add_argument("--ros", type=int, choices=(1, 2), default=1)
    parser.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3")
    parser.add_argument("--compressed", action="store_true", help="PNG CompressedImage messages")
    args = parser.parse_args()
    n = write_tum_bag(args.tum_dir, args.out, args.ros, args.storage, args.compressed)
    print(f"{args.out}: {n} messages")


if __name__ == "__main__":
    main()
