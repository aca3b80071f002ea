"""The built-in synthetic RGB-D scene: procedural layout, generation into a cache, and its loader.

`make_scene(seed)` draws a room (5-7 x 4-6 x 2.6-3 m) with textured walls, 5-8 objects and a smooth
camera loop that keeps clear of them; `generate_scene(...)` renders it (synthetic_scene.render_view)
into `<out_dir>/<hash of all parameters>/`:

    rgb/%06d.png      8-bit RGB
    depth/%06d.png    16-bit z-depth x 5000, 0 = invalid
    poses.txt         one row-major 4x4 camera-to-world (OpenCV axes) per line, 16 floats
    intrinsics.json   fx, fy, cx, cy, width, height, depth_scale
    mesh.ply          GT mesh of every rendered surface, world metres
    scene.json        parameters, room size, object primitives, camera path
    done              written last: a folder without it is regenerated, never read

The folder is written under a temporary name and renamed when complete, so a reader (or a second
process generating the same scene) never sees a half-written one. Depth noise and holes come from
their own random stream, so they change the depth only, never the scene or the path.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from neuv_slam.datasets import register_dataset
from neuv_slam.datasets.base import (
    DatasetError,
    RawImages,
    RGBDDataset,
    read_pose_lines,
)
from neuv_slam.datasets.frame import Intrinsics
from neuv_slam.datasets.synthetic_scene import (
    TEXTURE_KINDS,
    Box,
    Cylinder,
    Primitive,
    Room,
    Scene,
    Sphere,
    draw_texture,
    render_view,
)

__all__ = [
    "DEPTH_SCALE",
    "CameraPath",
    "SyntheticDataset",
    "generate_scene",
    "make_scene",
    "scene_key",
    "synthetic_intrinsics",
]

DEPTH_SCALE = 5000.0  # depth PNG units per metre
GENERATOR_VERSION = 1  # part of the cache key: bump whenever the generated output changes
PATH_CLEARANCE = 0.6  # metres between the camera path and any object (0.5 asked, plus margin)


# ---- camera path ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraPath:
    """A closed loop of camera centres and a slowly panning view, smooth (C-infinity) in the frame.

    Centre: (ax (cos u + w cos(2u + p0)), ay (sin u + w sin(3u + p1)), z0 + az sin(2u + p2)), u
    advancing by a constant step chosen so the mean speed is `step` metres per frame. View: yaw
    turning at `yaw_rate` rad/frame, pitch and roll oscillating gently, like a handheld sweep.
    """

    amp: tuple[float, float]
    wobble: float
    z0: float
    z_amp: float
    phases: tuple[float, ...]
    step: float
    yaw0: float
    yaw_rate: float
    pitch0: float
    pitch_amp: float
    roll_amp: float

    def positions(self, u: np.ndarray) -> np.ndarray:
        """u: (N,) loop parameter, radians. Returns (N, 3) camera centres, world metres."""
        (ax, ay), w, p = self.amp, self.wobble, self.phases
        return np.stack(
            [
                ax * (np.cos(u) + w * np.cos(2 * u + p[0])),
                ay * (np.sin(u) + w * np.sin(3 * u + p[1])),
                self.z0 + self.z_amp * np.sin(2 * u + p[2]),
            ],
            axis=1,
        )

    def poses(self, n_frames: int) -> np.ndarray:
        """(n_frames, 4, 4) float64 camera-to-world poses, OpenCV axes (x right, y down, z forward)."""
        fine = self.positions(np.linspace(0, 2 * math.pi, 4097))
        loop_length = np.linalg.norm(np.diff(fine, axis=0), axis=1).sum()
        i = np.arange(n_frames, dtype=np.float64)
        u = self.phases[3] + np.sign(self.yaw_rate) * 2 * math.pi * self.step / loop_length * i
        yaw = self.yaw0 + self.yaw_rate * i
        pitch = self.pitch0 + self.pitch_amp * np.sin(2 * math.pi * i / 150 + self.phases[4])
        roll = self.roll_amp * np.sin(2 * math.pi * i / 110 + self.phases[5])
        fwd = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], 1)
        right = np.stack([np.sin(yaw), -np.cos(yaw), 0 * yaw], axis=1)  # fwd x world up, normalised
        down = np.cross(fwd, right)
        c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
        c2w = np.tile(np.eye(4), (n_frames, 1, 1))
        c2w[:, :3, :3] = np.stack([c * right + s * down, c * down - s * right, fwd], axis=2)
        c2w[:, :3, 3] = self.positions(u)
        return c2w


def draw_path(rng: np.random.Generator, size: np.ndarray) -> CameraPath:
    """A camera loop around the middle of a room of `size` (3,) metres, >= 1 m from every wall."""
    return CameraPath(
        amp=(0.13 * float(size[0]), 0.13 * float(size[1])),
        wobble=0.07,
        z0=float(rng.uniform(1.3, 1.6)),
        z_amp=0.1,
        phases=tuple(float(x) for x in rng.uniform(0, 2 * math.pi, 6)),
        step=float(rng.uniform(0.015, 0.022)),
        yaw0=float(rng.uniform(0, 2 * math.pi)),
        yaw_rate=float(rng.choice([-1, 1]) * math.radians(rng.uniform(0.9, 1.2))),
        pitch0=-float(rng.uniform(0.15, 0.35)),
        pitch_amp=0.08,
        roll_amp=0.04,
    )


# ---- layout: room, objects -----------------------------------------------------------------------


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _draw_object(
    rng: np.random.Generator, kind: str, scale: float
) -> tuple[list[Primitive], float]:
    """Primitives of one object standing on the floor at xy = (0, 0), and its footprint radius."""

    def u(lo: float, hi: float) -> float:
        return float(rng.uniform(lo, hi)) * scale

    yaw = float(rng.uniform(0, math.pi))
    tex = draw_texture(rng, str(rng.choice(list(TEXTURE_KINDS))))
    if kind in ("box", "rotated_box", "panel"):
        if kind == "panel":  # thin board standing upright
            half = np.array([u(0.3, 0.5), 0.012, u(0.4, 0.7)])
        else:
            half = np.array([u(0.15, 0.4), u(0.15, 0.4), u(0.15, 0.5)])
        rot = _rot_z(0.0 if kind == "box" else yaw)
        return [Box(np.array([0.0, 0.0, half[2]]), rot, half, tex)], float(np.hypot(*half[:2]))
    if kind == "sphere":
        r = u(0.15, 0.35)
        return [Sphere(np.array([0.0, 0.0, r]), r, tex)], r
    if kind in ("cylinder", "pole"):
        r, hh = (u(0.1, 0.3), u(0.2, 0.6)) if kind == "cylinder" else (u(0.015, 0.03), u(0.6, 0.9))
        return [Cylinder(np.array([0.0, 0.0, hh]), np.eye(3), r, hh, tex)], r
    if kind == "lying_cylinder":
        r, hh = u(0.1, 0.2), u(0.25, 0.5)
        rot = _rot_z(yaw) @ np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
        return [Cylinder(np.array([0.0, 0.0, r]), rot, r, hh, tex)], math.hypot(r, hh)
    if kind == "table":
        hx, hy, height = u(0.35, 0.5), u(0.25, 0.4), float(rng.uniform(0.7, 0.78))
        rot, leg_r, top = _rot_z(yaw), 0.025, 0.02
        prims: list[Primitive] = [
            Box(np.array([0.0, 0.0, height - top]), rot, np.array([hx, hy, top]), tex)
        ]
        leg_tex = draw_texture(rng, "plain")
        leg_hh = (height - 2 * top) / 2
        for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            xy = rot[:2, :2] @ np.array([sx * (hx - 0.06), sy * (hy - 0.06)])
            prims.append(Cylinder(np.array([*xy, leg_hh]), np.eye(3), leg_r, leg_hh, leg_tex))
        return prims, math.hypot(hx, hy)
    raise ValueError(f"unknown object kind {kind!r}")


def _place_objects(
    rng: np.random.Generator, size: np.ndarray, path_xy: np.ndarray
) -> list[Primitive]:
    """5-8 objects on the floor, apart from each other, the walls and the camera path (path_xy (P, 2))."""
    pool = ["box", "rotated_box", "sphere", "cylinder", "lying_cylinder", "panel", "pole"]
    thin = str(rng.choice(["panel", "pole"]))
    kinds = ["table", "rotated_box", "sphere", "cylinder", thin]
    kinds += [str(k) for k in rng.choice(pool, size=int(rng.integers(0, 4)))]
    placed: list[tuple[np.ndarray, float]] = []
    objects: list[Primitive] = []
    for kind in kinds:
        for scale in (1.0, 0.85, 0.7, 0.55, 0.4):
            prims, rho = _draw_object(rng, kind, scale)
            lim = size[:2] / 2 - rho - 0.05
            cand = rng.uniform(-lim, lim, size=(256, 2))
            ok = np.linalg.norm(cand[:, None] - path_xy[None], axis=2).min(axis=1) >= (
                rho + PATH_CLEARANCE
            )
            for xy, r in placed:
                ok &= np.linalg.norm(cand - xy, axis=1) >= rho + r + 0.1
            if ok.any():
                xy = cand[np.argmax(ok)]
                placed.append((xy, rho))
                offset = np.array([xy[0], xy[1], 0.0])
                objects += [dataclasses.replace(p, center=p.center + offset) for p in prims]
                break
        else:
            raise RuntimeError(f"could not place a {kind} in a {size} room (generator bug)")
    return objects


def make_scene(seed: int) -> tuple[Scene, CameraPath]:
    """The room, its objects and the camera path that avoids them, drawn from `seed`."""
    rng = np.random.default_rng(seed)
    size = np.array([rng.uniform(5.0, 7.0), rng.uniform(4.0, 6.0), rng.uniform(2.6, 3.0)])
    path = draw_path(rng, size)
    walls = [str(k) for k in rng.permutation(["stripes", "blobs", "checker", "blobs"])]
    floor = str(rng.choice(["tiles", "checker"]))
    textures = tuple(draw_texture(rng, k) for k in [*walls, floor, "plain"])
    path_xy = path.positions(np.linspace(0, 2 * math.pi, 720, endpoint=False))[:, :2]  # full loop
    objects = _place_objects(rng, size, path_xy)
    return Scene(Room(size, textures), tuple(objects)), path


# ---- generation into the cache -------------------------------------------------------------------


def synthetic_intrinsics(width: int, height: int, fov_deg: float) -> Intrinsics:
    """Square-pixel pinhole with horizontal field of view fov_deg and a centred principal point."""
    f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
    return Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


_RULES = {  # parameter: (valid?, what is expected)
    "seed": (lambda v: isinstance(v, int) and v >= 0, "an integer >= 0"),
    "n_frames": (lambda v: isinstance(v, int) and v >= 1, "an integer >= 1"),
    "width": (lambda v: isinstance(v, int) and v >= 8, "an integer >= 8 (pixels)"),
    "height": (lambda v: isinstance(v, int) and v >= 8, "an integer >= 8 (pixels)"),
    "fov_deg": (lambda v: 10.0 <= v <= 150.0, "degrees in [10, 150]"),
    "depth_noise": (lambda v: 0.0 <= v <= 0.5, "a std in metres in [0, 0.5]"),
    "hole_fraction": (lambda v: 0.0 <= v < 1.0, "a fraction in [0, 1)"),
}


def _check_params(params: dict) -> None:
    for key, (valid, expected) in _RULES.items():
        if not valid(params[key]):  # NaN fails every comparison, so it is rejected too
            raise DatasetError(f"data.synthetic.{key}={params[key]!r}: expected {expected}")


def scene_key(**params: object) -> str:
    """Cache folder name: a hash of every generator parameter and the generator version."""
    blob = json.dumps({"version": GENERATOR_VERSION, **params}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _corrupt_depth(
    depth: np.ndarray, seed: int, frame: int, depth_noise: float, hole_fraction: float
) -> np.ndarray:
    """depth: (H, W) metres. Adds Gaussian noise (std metres) and sets blobs of holes to 0."""
    rng = np.random.default_rng([seed, frame, 0x5EED])  # own stream: the scene stays the same
    if depth_noise > 0:
        # Clamped so noise alone never turns a pixel invalid (0): holes are a separate option.
        depth = np.maximum(depth + rng.normal(0.0, depth_noise, depth.shape), 1 / DEPTH_SCALE)
    if hole_fraction > 0:
        # Thresholding blurred white noise at its quantile gives blobs covering exactly the fraction.
        sigma = max(1.5, min(depth.shape) / 30)
        field = cv2.GaussianBlur(rng.standard_normal(depth.shape), (0, 0), sigma)
        depth = np.where(field < np.quantile(field, hole_fraction), 0.0, depth)
    return depth


def _write_scene(folder: Path, params: dict) -> None:
    scene, path = make_scene(params["seed"])
    k = synthetic_intrinsics(params["width"], params["height"], params["fov_deg"])
    poses = path.poses(params["n_frames"])
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    for i, c2w in enumerate(poses):
        depth, rgb = render_view(scene, c2w, k)
        depth = _corrupt_depth(
            depth, params["seed"], i, params["depth_noise"], params["hole_fraction"]
        )
        raw = np.round(depth * DEPTH_SCALE)
        assert raw.max() <= np.iinfo(np.uint16).max, "room deeper than the 16-bit depth range"
        cv2.imwrite(str(folder / "depth" / f"{i:06d}.png"), raw.astype(np.uint16))
        bgr = np.round(rgb[..., ::-1] * 255).astype(np.uint8)
        cv2.imwrite(str(folder / "rgb" / f"{i:06d}.png"), bgr)
    (folder / "poses.txt").write_text(
        "".join(" ".join(f"{x:.17g}" for x in c2w.ravel()) + "\n" for c2w in poses)
    )
    intrinsics = {**dataclasses.asdict(k), "depth_scale": DEPTH_SCALE}
    (folder / "intrinsics.json").write_text(json.dumps(intrinsics, indent=2) + "\n")
    info = {"generator_version": GENERATOR_VERSION, "params": params, **scene.describe()}
    info["camera_path"] = dataclasses.asdict(path)
    (folder / "scene.json").write_text(json.dumps(info, indent=2) + "\n")
    scene.mesh().export(folder / "mesh.ply")
    (folder / "done").write_text("complete\n")


def generate_scene(
    seed: int,
    n_frames: int,
    width: int,
    height: int,
    fov_deg: float,
    depth_noise: float,
    hole_fraction: float,
    out_dir: str | Path,
) -> Path:
    """Render the scene of these parameters into `<out_dir>/<scene_key>/` unless already there.

    Returns the folder (layout in the module docstring). A complete folder (with `done`) is reused
    as is; an incomplete one is deleted and regenerated. DatasetError for out-of-range parameters.
    """
    params = {
        "seed": seed,
        "n_frames": n_frames,
        "width": width,
        "height": height,
        "fov_deg": float(fov_deg),
        "depth_noise": float(depth_noise),
        "hole_fraction": float(hole_fraction),
    }
    _check_params(params)
    final = Path(out_dir).expanduser() / scene_key(**params)
    if (final / "done").is_file():
        return final
    tmp = final.with_name(f"{final.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        _write_scene(tmp, params)
        if final.exists() and not (final / "done").is_file():
            shutil.rmtree(final)
        os.rename(tmp, final)
    except OSError:
        if not (final / "done").is_file():  # not another process finishing first: a real error
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


# ---- loader --------------------------------------------------------------------------------------


@register_dataset("synthetic")
class SyntheticDataset(RGBDDataset):
    """The built-in scene of `cfg.synthetic`, generated into its cache folder on first use."""

    requires_root = False  # the data lives in data.synthetic.cache_dir, data.root is unused
    default_depth_scale = DEPTH_SCALE

    def _open(self) -> None:
        s = self.cfg.synthetic
        self.root = generate_scene(
            s.seed,
            s.n_frames,
            s.width,
            s.height,
            s.fov_deg,
            s.depth_noise,
            s.hole_fraction,
            s.cache_dir,
        )
        path = self.root / "intrinsics.json"
        try:
            k = json.loads(path.read_text())
            self._k = Intrinsics(
                float(k["fx"]),
                float(k["fy"]),
                float(k["cx"]),
                float(k["cy"]),
                int(k["width"]),
                int(k["height"]),
            )
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{path}: expected fx, fy, cx, cy, width, height: {e}") from e
        self._poses = read_pose_lines(self.root / "poses.txt", expected=s.n_frames)

    @property
    def sequence(self) -> str:
        return f"synthetic_seed{self.cfg.synthetic.seed}"

    @property
    def mesh_path(self) -> Path:
        """The GT mesh (PLY, world metres) of the scene."""
        return self.root / "mesh.ply"

    @property
    def has_gt(self) -> bool:
        return True

    def _raw_len(self) -> int:
        return len(self._poses)

    def _raw_intrinsics(self) -> tuple[Intrinsics, str]:
        return self._k, str(self.root / "intrinsics.json")

    def _raw_files(self, raw_i: int) -> dict[str, str]:
        return {"rgb": f"rgb/{raw_i:06d}.png", "depth": f"depth/{raw_i:06d}.png"}

    def _read_images(self, raw_i: int) -> RawImages:
        files = self._raw_files(raw_i)
        return RawImages.read(
            self.root / files["rgb"], self.root / files["depth"], self.depth_scale
        )

    def _raw_pose(self, raw_i: int) -> np.ndarray | None:
        return self._poses[raw_i]
