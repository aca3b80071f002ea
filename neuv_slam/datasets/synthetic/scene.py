"""What the built-in synthetic scene is made of: textures, analytic primitives and a ray caster.

The layout is drawn in neuv_slam.datasets.synthetic.generator; this module holds what it is made of. World
frame: z up, floor at z = 0, room centred on the z axis; cameras use OpenCV axes
(docs/conventions.md).
Rendering intersects the analytic primitives exactly (one vectorised pass over the pixels per
primitive). The GT mesh tessellates them with vertices *on* the analytic surfaces and a chord
error below MESH_TOL: rendering the analytic shapes keeps depth exact and costs nothing per
triangle, while the inscribed tessellation bounds every rendered point's distance to the mesh.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import trimesh

from neuv_slam.datasets.frame import Intrinsics
from neuv_slam.datasets.synthetic.texture import TEXTURE_KINDS, Texture, draw_texture

__all__ = [
    "MESH_TOL",
    "TEXTURE_KINDS",
    "Box",
    "Cylinder",
    "Primitive",
    "Room",
    "Scene",
    "Sphere",
    "Texture",
    "draw_texture",
    "render_view",
]

MESH_TOL = 2e-4  # metres: largest distance from an analytic surface to its tessellation
# Fixed light for view-independent shading (the colour decoder has no view direction).
_LIGHT = np.array([0.35, -0.25, 0.9]) / np.linalg.norm([0.35, -0.25, 0.9])
_EPS = 1e-9
_OTHER_AXES = np.array([[1, 2], [0, 2], [0, 1]])


# ---- primitives ----------------------------------------------------------------------------------


def _slab(o: np.ndarray, d: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit t of rays o + t d (o: (3,), d: (N, 3), local frame) with the box |x| <= half."""
    t_near, t_far = np.full(len(d), -np.inf), np.full(len(d), np.inf)
    for a in range(3):  # per axis: numpy reductions over a length-3 last axis are slow
        da = np.where(d[:, a] == 0, 1e-300, d[:, a])  # axis-parallel rays: +-inf bounds, no NaN
        t1, t2 = (-half[a] - o[a]) / da, (half[a] - o[a]) / da
        t_near = np.maximum(t_near, np.minimum(t1, t2))
        t_far = np.minimum(t_far, np.maximum(t1, t2))
    return t_near, t_far


def _box_face(pl: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Face of local points pl (N, 3) on a box surface: axis k (N,), side sign (N,), coords (N, 2)."""
    r = np.abs(pl) / half
    k = np.where((r[:, 0] >= r[:, 1]) & (r[:, 0] >= r[:, 2]), 0, np.where(r[:, 1] >= r[:, 2], 1, 2))
    sign = np.sign(pl[np.arange(len(pl)), k])
    return k, sign, np.take_along_axis(pl, _OTHER_AXES[k], axis=1)


def _pose(rot: np.ndarray, center: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot, center
    return T


@dataclass(frozen=True, eq=False)
class Box:
    """Oriented box. center (3,) world metres; rot (3, 3) local-to-world; half (3,) half extents, m."""

    center: np.ndarray
    rot: np.ndarray
    half: np.ndarray
    texture: Texture

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """o: (3,) world origin outside the box; d: (N, 3) unit directions. Returns t (N,), inf = miss."""
        tn, tf = _slab((o - self.center) @ self.rot, d @ self.rot, self.half)
        return np.where((tn <= tf) & (tn > _EPS), tn, np.inf)

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p: (N, 3) world points on the surface. Returns unit normals (N, 3) world, albedo (N, 3)."""
        k, sign, st = _box_face((p - self.center) @ self.rot, self.half)
        n = np.zeros_like(p)
        n[np.arange(len(p)), k] = sign
        return n @ self.rot.T, self.texture.albedo(st)

    @property
    def bound_radius(self) -> float:
        return float(np.linalg.norm(self.half))

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.creation.box(extents=2 * self.half, transform=_pose(self.rot, self.center))


@dataclass(frozen=True, eq=False)
class Sphere:
    """Sphere. center (3,) world metres; radius metres."""

    center: np.ndarray
    radius: float
    texture: Texture

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """o: (3,) world origin outside the sphere; d: (N, 3) unit directions. Returns t (N,)."""
        oc = o - self.center
        b = d @ oc
        disc = b * b - (oc @ oc - self.radius**2)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        return np.where((disc >= 0) & (t > _EPS), t, np.inf)

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p: (N, 3) world points on the surface. Returns unit normals (N, 3), albedo (N, 3)."""
        n = (p - self.center) / self.radius
        lon = np.arctan2(n[:, 1], n[:, 0]) * self.radius
        lat = np.arcsin(np.clip(n[:, 2], -1.0, 1.0)) * self.radius
        return n, self.texture.albedo(np.stack([lon, lat], axis=1))

    @property
    def bound_radius(self) -> float:
        return self.radius

    def mesh(self) -> trimesh.Trimesh:
        # Finest subdivision needed for the chord error: r minus the smallest centre-face distance.
        for subdivisions in range(2, 9):
            m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=self.radius)
            plane_dist = np.abs((m.triangles_center * m.face_normals).sum(axis=1))
            if self.radius - plane_dist.min() <= MESH_TOL:
                break
        m.apply_translation(self.center)
        return m


@dataclass(frozen=True, eq=False)
class Cylinder:
    """Capped cylinder along its local z. center (3,) world; rot (3, 3) local-to-world; metres."""

    center: np.ndarray
    rot: np.ndarray
    radius: float
    half_height: float
    texture: Texture

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """o: (3,) world origin outside the cylinder; d: (N, 3) unit directions. Returns t (N,)."""
        ol, dl = (o - self.center) @ self.rot, d @ self.rot
        a = np.maximum(dl[:, 0] ** 2 + dl[:, 1] ** 2, 1e-300)
        b = dl[:, 0] * ol[0] + dl[:, 1] * ol[1]
        disc = b * b - a * (ol[0] ** 2 + ol[1] ** 2 - self.radius**2)
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        ok = (disc >= 0) & (t_side > _EPS) & (np.abs(ol[2] + t_side * dl[:, 2]) <= self.half_height)
        t = np.where(ok, t_side, np.inf)
        dz = np.where(dl[:, 2] == 0, 1e-300, dl[:, 2])
        for z_cap in (-self.half_height, self.half_height):
            t_cap = (z_cap - ol[2]) / dz
            x, y = ol[0] + t_cap * dl[:, 0], ol[1] + t_cap * dl[:, 1]
            ok = (t_cap > _EPS) & (x * x + y * y <= self.radius**2)
            t = np.where(ok, np.minimum(t, t_cap), t)
        return t

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p: (N, 3) world points on the surface. Returns unit normals (N, 3), albedo (N, 3)."""
        pl = (p - self.center) @ self.rot
        rho = np.hypot(pl[:, 0], pl[:, 1])
        cap = np.abs(np.abs(pl[:, 2]) - self.half_height) < np.abs(rho - self.radius)
        n = np.where(
            cap[:, None],
            np.stack([0 * rho, 0 * rho, np.sign(pl[:, 2])], axis=1),
            np.stack([pl[:, 0], pl[:, 1], 0 * rho], axis=1) / np.maximum(rho, 1e-12)[:, None],
        )
        around = np.arctan2(pl[:, 1], pl[:, 0]) * self.radius
        st = np.where(cap[:, None], pl[:, :2], np.stack([around, pl[:, 2]], axis=1))
        return n @ self.rot.T, self.texture.albedo(st)

    @property
    def bound_radius(self) -> float:
        return math.hypot(self.radius, self.half_height)

    def mesh(self) -> trimesh.Trimesh:
        # Chord error of an inscribed n-gon is r (1 - cos(pi / n)).
        sections = math.ceil(math.pi / math.acos(1 - min(MESH_TOL / self.radius, 1.0)))
        return trimesh.creation.cylinder(
            radius=self.radius,
            height=2 * self.half_height,
            sections=max(sections, 8),
            transform=_pose(self.rot, self.center),
        )


@dataclass(frozen=True, eq=False)
class Room:
    """Inside of the box [-Lx/2, Lx/2] x [-Ly/2, Ly/2] x [0, Lz]; size (3,) metres.

    textures: one per face, ordered -x, +x, -y, +y walls, floor, ceiling.
    """

    size: np.ndarray
    textures: tuple[Texture, ...]

    @property
    def center(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.size[2] / 2])

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """o: (3,) world origin inside the room; d: (N, 3) unit directions. Returns exit t (N,)."""
        return _slab(o - self.center, d, self.size / 2)[1]

    def surface(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p: (N, 3) world points on the walls. Returns inward unit normals (N, 3), albedo (N, 3)."""
        k, sign, st = _box_face(p - self.center, self.size / 2)
        n = np.zeros_like(p)
        n[np.arange(len(p)), k] = -sign
        face = 2 * k + (sign > 0)
        albedo = np.zeros_like(p)
        for f, texture in enumerate(self.textures):
            m = face == f
            if m.any():
                albedo[m] = texture.albedo(st[m])
        return n, albedo

    def mesh(self) -> trimesh.Trimesh:
        m = trimesh.creation.box(extents=self.size, transform=_pose(np.eye(3), self.center))
        m.invert()  # normals point into the room, towards the cameras
        return m


Primitive = Box | Sphere | Cylinder


@dataclass(frozen=True, eq=False)
class Scene:
    """What is rendered: a room and the primitives of its objects."""

    room: Room
    objects: tuple[Primitive, ...]

    def mesh(self) -> trimesh.Trimesh:
        """GT triangle mesh of every rendered surface (room inside + objects), world metres."""
        return trimesh.util.concatenate([self.room.mesh(), *(p.mesh() for p in self.objects)])

    def describe(self) -> dict:
        """JSON-ready summary (room size, object primitives) written next to the frames."""

        def prim(p: Primitive) -> dict:
            out = {"type": type(p).__name__.lower(), "texture": p.texture.kind}
            for f in dataclasses.fields(p):
                v = getattr(p, f.name)
                if f.name != "texture":
                    out[f.name] = np.asarray(v).tolist()
            return out

        return {"room_size": self.room.size.tolist(), "primitives": [prim(p) for p in self.objects]}


# ---- rendering -----------------------------------------------------------------------------------


def _screen_rect(
    center: np.ndarray, radius: float, c2w: np.ndarray, k: Intrinsics
) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (v0, v1, u0, u1) holding the projection of a bounding sphere, None if behind."""
    pc = (center - c2w[:3, 3]) @ c2w[:3, :3]
    corners = pc + radius * np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    if corners[:, 2].max() <= 0:
        return None
    if corners[:, 2].min() <= 1e-3:  # the cube straddles the camera plane: no finite bound
        return 0, k.height, 0, k.width
    u = k.fx * corners[:, 0] / corners[:, 2] + k.cx
    v = k.fy * corners[:, 1] / corners[:, 2] + k.cy
    u0, u1 = max(0, math.floor(u.min())), min(k.width, math.ceil(u.max()) + 1)
    v0, v1 = max(0, math.floor(v.min())), min(k.height, math.ceil(v.max()) + 1)
    return (v0, v1, u0, u1) if u0 < u1 and v0 < v1 else None


def render_view(scene: Scene, c2w: np.ndarray, k: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Exact ray cast of the scene through every pixel centre of the camera k.

    c2w: (4, 4) float64 camera-to-world, OpenCV axes. Returns depth (H, W) float64 z-depth metres
    (every pixel hits a wall, so all are valid) and rgb (H, W, 3) float64 in [0, 1], shaded from the
    surface normal only (half-Lambert under a fixed light: view-independent).
    """
    fx, fy, cx, cy, width, height = k.fx, k.fy, k.cx, k.cy, k.width, k.height
    v, u = np.meshgrid(
        np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij"
    )
    d_cam = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)
    d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
    d = d_cam @ c2w[:3, :3].T
    o = c2w[:3, 3]
    t = scene.room.intersect(o, d.reshape(-1, 3)).reshape(height, width)
    hit = np.zeros((height, width), dtype=np.int64)
    for idx, prim in enumerate(scene.objects, start=1):
        rect = _screen_rect(prim.center, prim.bound_radius, c2w, k)
        if rect is None:
            continue
        v0, v1, u0, u1 = rect
        t_k = prim.intersect(o, d[v0:v1, u0:u1].reshape(-1, 3)).reshape(v1 - v0, u1 - u0)
        closer = t_k < t[v0:v1, u0:u1]
        t[v0:v1, u0:u1][closer] = t_k[closer]
        hit[v0:v1, u0:u1][closer] = idx
    # Shade each primitive's pixels as one contiguous run of the pixels sorted by hit id.
    order = np.argsort(hit.ravel(), kind="stable")
    bounds = np.searchsorted(hit.ravel()[order], np.arange(len(scene.objects) + 2))
    p = (o + t.reshape(-1, 1) * d.reshape(-1, 3))[order]
    normals, albedo = np.empty_like(p), np.empty_like(p)
    for idx, prim in enumerate((scene.room, *scene.objects)):
        run = slice(bounds[idx], bounds[idx + 1])
        if run.stop > run.start:
            normals[run], albedo[run] = prim.surface(p[run])
    rgb = np.empty_like(p)
    rgb[order] = albedo * (0.4 + 0.6 * (0.5 + 0.5 * normals @ _LIGHT))[:, None]
    return t * d_cam[..., 2], np.clip(rgb.reshape(height, width, 3), 0.0, 1.0)
