"""ROS bags: a ROS 1 `.bag` file or a ROS 2 bag folder (sqlite3 or mcap), read with the pure-Python
`rosbags` package (`pip install 'neuv-slam[rosbag]'`; no ROS install).

Topics (data.rosbag.*): the colour and depth image topics, sensor_msgs Image or CompressedImage
(encodings: datasets/ros_messages.py), are the configured ones, else the bag's only topic of each
kind; a bag with none or with two candidates of a kind is a DatasetError listing its image topics.
Depth must be registered to the colour camera (e.g. RealSense's aligned_depth_to_color, OpenNI's
depth_registered): the two images share the colour camera's intrinsics. Those come from the
CameraInfo topic (configured, else the only one, else the one beside the colour topic), overridden
by data.fx/fy/cx/cy as in every loader; a bag without CameraInfo needs all four set. 16-bit depth is
in millimetres unless data.depth_scale says otherwise; 32FC1 depth is metres.

Times are the messages' header.stamp. Colour and depth are paired as the TUM loader pairs them
(`associate`, within data.max_time_diff, each image used once), and ground truth, from a PoseStamped
or TransformStamped topic (data.rosbag.pose_topic) or a TUM trajectory file (data.rosbag.gt_file),
is looked up at the colour image's stamp within the same tolerance. Its poses are taken as the colour
camera's optical frame (OpenCV axes: x right, y down, z forward, as ROS optical frames) in the world.

Images are read on demand: the bag is indexed once (stamp and position of each message), and each
frame's two messages are fetched by their recording time.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from neuv_slam.datasets import register_dataset
from neuv_slam.datasets.base import DatasetError, RawImages, RGBDDataset
from neuv_slam.datasets.frame import Intrinsics
from neuv_slam.datasets.ros_messages import (
    COMPRESSED,
    IMAGE,
    camera_from_info,
    decode_color,
    decode_depth,
    describe,
    image_kind,
    pose_row,
    stamp_seconds,
)
from neuv_slam.datasets.tum import (
    QUAT_NORM_TOL,
    associate,
    pose_matrices,
    poses_at,
    read_tum_trajectory,
)

__all__ = ["RosbagDataset", "open_bag"]

CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/TransformStamped")
log = logging.getLogger("neuv_slam")


class _Message(NamedTuple):
    """Where one message is: its header stamp (s), connection, recording time (ns) and its rank
    among that connection's messages recorded at that time."""

    stamp: float
    connection: Any
    time: int
    rank: int


def open_bag(path: Path) -> Any:
    """An opened rosbags AnyReader on a ROS 1 .bag or ROS 2 bag folder; DatasetError if unreadable."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.rosbag1 import ReaderError as Ros1Error
        from rosbags.rosbag2 import ReaderError as Ros2Error
    except ModuleNotFoundError as e:
        raise DatasetError(
            "data.dataset=rosbag needs the rosbags package: pip install 'neuv-slam[rosbag]'"
        ) from e
    if not str(path) or str(path) == ".":
        raise DatasetError("data.root is empty: set the ROS bag (a ROS 1 .bag or ROS 2 bag folder)")
    if not path.exists():
        raise DatasetError(f"ROS bag not found: {path} (data.root)")
    reader = AnyReader([path])
    try:
        reader.open()
    except (AnyReaderError, Ros1Error, Ros2Error) as e:
        raise DatasetError(
            f"cannot read ROS bag {path}: {e} (expected a ROS 1 .bag file or a ROS 2 bag folder "
            "with metadata.yaml)"
        ) from e
    return reader


@register_dataset("rosbag")
class RosbagDataset(RGBDDataset):
    """Colour, depth, CameraInfo and optional ground truth from a ROS bag (module docstring)."""

    requires_root = False  # a ROS 1 bag is a file: open_bag checks the path
    default_depth_scale = 1000.0  # 16UC1 depth in millimetres, the ROS drivers' convention

    def _open(self) -> None:
        self._reader = open_bag(self.root)
        self._lock = threading.Lock()  # the prefetch thread and the runner share the reader
        rc = self.cfg.rosbag
        images = self._image_topics()
        color = _choose("color", rc.color_topic, images, self.root)
        depth = _choose("depth", rc.depth_topic, images, self.root)
        self._types = {t: images[t][0] for t in (color, depth)}
        self._topics = (color, depth)
        colour_msgs, depth_msgs = self._index(color), self._index(depth)
        ia, ib = associate(
            np.array([m.stamp for m in colour_msgs]),
            np.array([m.stamp for m in depth_msgs]),
            self.cfg.max_time_diff,
        )
        if len(ia) == 0:
            raise DatasetError(
                f"{self.root}: no {color} / {depth} pair within data.max_time_diff="
                f"{self.cfg.max_time_diff} s (header stamps)"
            )
        self._pairs = [(colour_msgs[a], depth_msgs[b]) for a, b in zip(ia, ib, strict=True)]
        self._stamps = np.array([c.stamp for c, _ in self._pairs])
        self._info_topic = self._camera_info_topic(color)
        self._gt = self._read_gt()

    @property
    def sequence(self) -> str:
        return self.root.stem if self.root.is_file() else self.root.name

    # ---- topics ----------------------------------------------------------------------------------

    def _connections(self, topic: str) -> list:
        return [c for c in self._reader.connections if c.topic == topic]

    def _image_topics(self) -> dict[str, tuple[str, str | None, str]]:
        """Image topics with messages -> (message type, "color" / "depth" / None, description),
        classified by each topic's first message."""
        conns = [c for c in self._reader.connections if c.msgtype in (IMAGE, COMPRESSED)]
        wanted = {c.topic for c in conns}
        found: dict[str, tuple[str, str | None, str]] = {}
        with self._lock:
            for conn, _, raw in self._reader.messages(connections=conns):
                if conn.topic not in found:
                    msg = self._reader.deserialize(raw, conn.msgtype)
                    kind = image_kind(conn.msgtype, msg)
                    found[conn.topic] = (conn.msgtype, kind, describe(conn.msgtype, msg))
                if len(found) == len(wanted):
                    break
        return dict(sorted(found.items()))

    def _index(self, topic: str) -> list[_Message]:
        """The topic's messages, ordered by header stamp (stable for equal stamps)."""
        out, seen = [], Counter()
        with self._lock:
            for conn, t, raw in self._reader.messages(connections=self._connections(topic)):
                msg = self._reader.deserialize(raw, conn.msgtype)
                out.append(_Message(stamp_seconds(msg.header), conn, t, seen[(conn.id, t)]))
                seen[(conn.id, t)] += 1
        return sorted(out, key=lambda m: m.stamp)

    def _fetch(self, m: _Message) -> Any:
        """The deserialised message at m (fetched by its recording time)."""
        with self._lock:
            found = self._reader.messages(connections=[m.connection], start=m.time, stop=m.time + 1)
            try:
                for rank, (conn, _, raw) in enumerate(found):
                    if rank == m.rank:
                        return self._reader.deserialize(raw, conn.msgtype)
            finally:
                found.close()
        raise DatasetError(f"{self.root}: message of {m.connection.topic} at {m.stamp} s vanished")

    def _camera_info_topic(self, color: str) -> str | None:
        """The configured CameraInfo topic, else the only one, else the one beside the colour topic."""
        infos = sorted({c.topic for c in self._reader.connections if c.msgtype == CAMERA_INFO})
        configured = self.cfg.rosbag.camera_info_topic
        if configured:
            if configured not in infos:
                raise DatasetError(
                    f"data.rosbag.camera_info_topic={configured!r}: no such CameraInfo topic in "
                    f"{self.root}; its CameraInfo topics: {', '.join(infos) or '(none)'}"
                )
            return configured
        beside = color.rsplit("/", 1)[0] + "/camera_info"
        if len(infos) <= 1 or beside in infos:
            return beside if beside in infos else (infos[0] if infos else None)
        raise DatasetError(
            f"{self.root} has {len(infos)} CameraInfo topics and none beside {color}: "
            f"{', '.join(infos)}; choose one with data.rosbag.camera_info_topic"
        )

    # ---- ground truth ----------------------------------------------------------------------------

    def _read_gt(self) -> list[np.ndarray | None] | None:
        rc = self.cfg.rosbag
        if rc.gt_file:
            path = Path(rc.gt_file).expanduser()
            if not path.is_file():
                raise DatasetError(f"ground-truth file not found: {path} (data.rosbag.gt_file)")
            gt_t, gt_poses = read_tum_trajectory(path)
            where = str(path)
        elif rc.pose_topic:
            gt_t, gt_poses = self._pose_topic(rc.pose_topic)
            where = f"{self.root} {rc.pose_topic}"
        else:
            return None
        order = np.argsort(gt_t, kind="stable")
        poses = poses_at(gt_t[order], gt_poses[order], self._stamps, self.cfg.max_time_diff)
        if poses is None:
            log.warning(
                "%s covers %.3f-%.3f s but no frame (%.3f-%.3f s) has a pose there within "
                "data.max_time_diff=%g s: running without ground truth",
                where,
                gt_t.min(),
                gt_t.max(),
                self._stamps[0],
                self._stamps[-1],
                self.cfg.max_time_diff,
            )
        return poses

    def _pose_topic(self, topic: str) -> tuple[np.ndarray, np.ndarray]:
        """(N,) header stamps and (N, 4, 4) poses of a PoseStamped / TransformStamped topic."""
        conns = self._connections(topic)
        if not conns or conns[0].msgtype not in POSE_TYPES:
            poses = sorted({c.topic for c in self._reader.connections if c.msgtype in POSE_TYPES})
            raise DatasetError(
                f"data.rosbag.pose_topic={topic!r}: no PoseStamped or TransformStamped topic of "
                f"that name in {self.root}; its pose topics: {', '.join(poses) or '(none)'}"
            )
        stamps, rows = [], []
        with self._lock:
            for conn, _, raw in self._reader.messages(connections=conns):
                msg = self._reader.deserialize(raw, conn.msgtype)
                stamps.append(stamp_seconds(msg.header))
                rows.append(pose_row(conn.msgtype, msg))
        if not rows:
            raise DatasetError(f"{self.root}: pose topic {topic} has no messages")
        data = np.array(rows)
        norms = np.linalg.norm(data[:, 3:], axis=1)
        bad = np.flatnonzero(np.abs(norms - 1) > QUAT_NORM_TOL)
        if bad.size:
            raise DatasetError(
                f"{self.root} {topic}: message at {stamps[bad[0]]} s has a quaternion of norm "
                f"{norms[bad[0]]:.4g}, expected a unit quaternion (within {QUAT_NORM_TOL:g})"
            )
        return np.array(stamps), pose_matrices(data[:, :3], data[:, 3:])

    # ---- RGBDDataset -----------------------------------------------------------------------------

    def _raw_len(self) -> int:
        return len(self._pairs)

    def _raw_intrinsics(self) -> tuple[Intrinsics, str]:
        self._coeffs = None
        topic = self._info_topic
        if topic is not None:
            where = f"camera_info topic {topic} of {self.root}"
            k, self._coeffs = camera_from_info(self._first_message(topic), where)
            return k, where
        c = self.cfg
        if None in (c.fx, c.fy, c.cx, c.cy):
            raise DatasetError(
                f"{self.root} has no CameraInfo topic: set data.fx, data.fy, data.cx, data.cy "
                "(pixels, of the colour camera)"
            )
        rgb = self._read_images(0).rgb
        return Intrinsics(c.fx, c.fy, c.cx, c.cy, rgb.shape[1], rgb.shape[0]), "the config"

    def _first_message(self, topic: str) -> Any:
        with self._lock:
            for conn, _, raw in self._reader.messages(connections=self._connections(topic)):
                return self._reader.deserialize(raw, conn.msgtype)
        raise DatasetError(f"{self.root}: CameraInfo topic {topic} has no messages")

    def _raw_distortion(self) -> list[float] | None:
        return self._coeffs

    def _read_images(self, raw_i: int) -> RawImages:
        (color, depth), (c, d) = self._topics, self._pairs[raw_i]
        where_c = f"{self.root} {color} message stamped {c.stamp:.6f} s"
        where_d = f"{self.root} {depth} message stamped {d.stamp:.6f} s"
        rgb = decode_color(self._types[color], self._fetch(c), where_c)
        depth_m = decode_depth(self._types[depth], self._fetch(d), self.depth_scale, where_d)
        return RawImages(rgb, depth_m, where_c, where_d)

    def _raw_timestamp(self, raw_i: int) -> float:
        return self._pairs[raw_i][0].stamp

    def _raw_depth_timestamp(self, raw_i: int) -> float:
        return self._pairs[raw_i][1].stamp

    def _raw_pose(self, raw_i: int) -> np.ndarray | None:
        return None if self._gt is None else self._gt[raw_i]

    @property
    def has_gt(self) -> bool:
        return self._gt is not None


def _choose(role: str, configured: str, images: dict, bag: Path) -> str:
    """The colour or depth topic: the configured one, else the only candidate; else DatasetError
    listing the bag's image topics."""
    key = f"data.rosbag.{role}_topic"
    listed = ", ".join(f"{t} ({desc})" for t, (_, _, desc) in images.items()) or "(none)"
    if configured:
        if configured not in images:
            raise DatasetError(
                f"{key}={configured!r}: no such image topic in {bag}; its image topics: {listed}"
            )
        if images[configured][1] != role:
            raise DatasetError(
                f"{key}={configured!r} is {images[configured][2]}, not a {role} image; "
                f"image topics of {bag}: {listed}"
            )
        return configured
    candidates = [t for t, (_, kind, _) in images.items() if kind == role]
    if len(candidates) == 1:
        return candidates[0]
    what = "no" if not candidates else f"{len(candidates)} candidate"
    raise DatasetError(
        f"{bag} has {what} {role} image topics (choose one with {key}); its image topics: {listed}"
    )
