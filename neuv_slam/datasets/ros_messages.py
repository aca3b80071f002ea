"""ROS messages to arrays: sensor_msgs Image / CompressedImage, CameraInfo, and the pose messages
(geometry_msgs PoseStamped, TransformStamped). Pure functions on deserialised messages (rosbags'
message classes, or any object with the same fields), so they need no ROS install.

Encodings (REP 118 for depth): colour rgb8, bgr8, rgba8, bgra8, mono8 (or a compressed JPEG/PNG);
depth 16UC1 / mono16 in raw units (metres = value / depth_scale; 1000 for millimetres, the ROS
drivers' convention) and 32FC1 in metres, NaN and +-Inf meaning no reading (read as 0). Compressed
depth is either image_transport's compressedDepth (a 12-byte header, then a PNG) or a plain 16-bit
PNG with a depth encoding before the ';' of its format.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np

from neuv_slam.datasets.files import DatasetError, check_depth, decode_rgb
from neuv_slam.datasets.frame import Intrinsics

__all__ = [
    "COLOR_ENCODINGS",
    "DEPTH_ENCODINGS",
    "camera_from_info",
    "decode_color",
    "decode_depth",
    "image_kind",
    "pose_row",
    "stamp_seconds",
]

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
# encoding -> (channels, order of the RGB channels in the pixel)
COLOR_ENCODINGS = {"rgb8": (3, [0, 1, 2]), "bgr8": (3, [2, 1, 0]), "rgba8": (4, [0, 1, 2])}
COLOR_ENCODINGS |= {"bgra8": (4, [2, 1, 0]), "mono8": (1, [0, 0, 0])}
DEPTH_ENCODINGS = {"16UC1": np.uint16, "mono16": np.uint16, "32FC1": np.float32}
# image_transport's compressed_depth_image_transport::ConfigHeader: int32 format, float32 A, float32 B
_COMPRESSED_DEPTH_HEADER = struct.Struct("<iff")
# Camera models whose coefficients are OpenCV's k1 k2 p1 p2 k3 [k4 k5 k6], in that order.
_OPENCV_MODELS = ("plumb_bob", "rational_polynomial")


def stamp_seconds(header) -> float:
    """header.stamp in seconds, rounded as the decimal text `sec.nanosec` would be.

    Parsing the decimal (correctly rounded) gives the float a text index with those digits has (TUM's
    rgb.txt), where sec + nanosec * 1e-9 may land one ulp away.
    """
    stamp = header.stamp
    return float(f"{stamp.sec}.{stamp.nanosec:09d}")


def _encoding(msgtype: str, msg) -> str:
    """The pixel encoding (Image) or the part of a CompressedImage's format before ';'."""
    return msg.encoding if msgtype == IMAGE else msg.format.split(";")[0].strip()


def image_kind(msgtype: str, msg) -> str | None:
    """ "color", "depth" or None (an encoding this loader does not read) for an image message."""
    if msgtype == COMPRESSED:
        if "compresseddepth" in msg.format.lower() or _encoding(msgtype, msg) in DEPTH_ENCODINGS:
            return "depth"
        return "color"
    encoding = msg.encoding
    return (
        "color" if encoding in COLOR_ENCODINGS else "depth" if encoding in DEPTH_ENCODINGS else None
    )


def describe(msgtype: str, msg) -> str:
    """Short type and encoding of an image message, for the topic lists in error messages."""
    if msgtype == IMAGE:
        return f"Image {msg.encoding}"
    return f"CompressedImage {msg.format!r}"


def _pixels(msg, dtype: np.dtype, channels: int, where: str) -> np.ndarray:
    """(H, W, channels) array of a raw Image's rows (row padding in `step` dropped), native order."""
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = msg.width * channels * dt.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.step < row or data.size < msg.step * msg.height:
        raise DatasetError(
            f"{where}: {msg.encoding} image of {msg.width}x{msg.height} needs {row} bytes per row "
            f"and {row * msg.height} in all, got step {msg.step} and {data.size} bytes"
        )
    rows = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    pixels = np.ascontiguousarray(rows).view(dt).reshape(msg.height, msg.width, channels)
    return pixels.astype(dt.newbyteorder("="), copy=False)


def decode_color(msgtype: str, msg, where: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a colour Image or CompressedImage; DatasetError naming `where`."""
    if msgtype == COMPRESSED:
        return decode_rgb(bytes(msg.data), where)
    if msg.encoding not in COLOR_ENCODINGS:
        raise DatasetError(
            f"{where}: colour encoding {msg.encoding!r}, expected one of "
            f"{', '.join(COLOR_ENCODINGS)}"
        )
    channels, order = COLOR_ENCODINGS[msg.encoding]
    return np.ascontiguousarray(_pixels(msg, np.uint8, channels, where)[:, :, order])


def _metric(raw: np.ndarray, where: str) -> np.ndarray:
    """float32 metres of 32FC1 depth: no reading (NaN, +-Inf, REP 118) becomes 0."""
    depth = np.where(np.isfinite(raw), raw, 0).astype(np.float32)
    return check_depth(depth, 1.0, where)


def _compressed_depth(msg, depth_scale: float, where: str) -> np.ndarray:
    data = bytes(msg.data)
    if "compresseddepth" in msg.format.lower():
        _, quant_a, quant_b = _COMPRESSED_DEPTH_HEADER.unpack_from(data)
        data = data[_COMPRESSED_DEPTH_HEADER.size :]
    raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"{where}: cannot decode the compressed depth image ({msg.format!r})")
    if _encoding(COMPRESSED, msg) == "32FC1":
        if "compresseddepth" not in msg.format.lower():
            raise DatasetError(f"{where}: 32FC1 depth compressed as {msg.format!r} is not read")
        # compressedDepth stores quantised inverse depth: z = A / (v - B), v = 0 for no reading.
        inv = raw.astype(np.float64)
        z = np.divide(quant_a, inv - quant_b, out=np.zeros_like(inv), where=raw > 0)
        return _metric(z.astype(np.float32), where)
    return check_depth(raw, depth_scale, where)


def decode_depth(msgtype: str, msg, depth_scale: float, where: str) -> np.ndarray:
    """(H, W) float32 metres of a depth Image or CompressedImage, 0 = no reading.

    16-bit depth is divided by depth_scale (raw units per metre); 32FC1 is metres already.
    """
    if msgtype == COMPRESSED:
        return _compressed_depth(msg, depth_scale, where)
    dtype = DEPTH_ENCODINGS.get(msg.encoding)
    if dtype is None:
        raise DatasetError(
            f"{where}: depth encoding {msg.encoding!r}, expected one of {', '.join(DEPTH_ENCODINGS)}"
        )
    raw = _pixels(msg, dtype, 1, where)[:, :, 0]
    return _metric(raw, where) if dtype is np.float32 else check_depth(raw, depth_scale, where)


def camera_from_info(msg, where: str) -> tuple[Intrinsics, list[float] | None]:
    """Intrinsics and OpenCV distortion coefficients (None where all zero) of a CameraInfo.

    ROS 1 names the fields K and D, ROS 2 k and d. A model other than plumb_bob or
    rational_polynomial with non-zero coefficients (e.g. equidistant) is a DatasetError: frames
    read as pinhole would be silently wrong.
    """
    k = np.asarray(msg.k if hasattr(msg, "k") else msg.K, dtype=np.float64)
    d = np.asarray(msg.d if hasattr(msg, "d") else msg.D, dtype=np.float64)
    if k.size != 9:
        raise DatasetError(f"{where}: camera matrix K has {k.size} values, expected 9")
    intrinsics = Intrinsics(
        float(k[0]), float(k[4]), float(k[2]), float(k[5]), int(msg.width), int(msg.height)
    )
    if not d.any():
        return intrinsics, None
    if msg.distortion_model not in _OPENCV_MODELS or d.size not in (4, 5, 8):
        raise DatasetError(
            f"{where}: distortion model {msg.distortion_model!r} with {d.size} coefficients; "
            f"expected {' or '.join(_OPENCV_MODELS)} with 4, 5 or 8 (OpenCV's order)"
        )
    return intrinsics, [float(x) for x in d]


def pose_row(msgtype: str, msg) -> np.ndarray:
    """(7,) float64 tx ty tz qx qy qz qw of a PoseStamped or TransformStamped."""
    if msgtype == "geometry_msgs/msg/PoseStamped":
        t, q = msg.pose.position, msg.pose.orientation
    else:
        t, q = msg.transform.translation, msg.transform.rotation
    return np.array([t.x, t.y, t.z, q.x, q.y, q.z, q.w], dtype=np.float64)
