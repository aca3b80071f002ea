"""Procedural textures of the built-in synthetic scene: value noise and patterns on surface coordinates."""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["TEXTURE_KINDS", "Texture", "draw_texture"]


def _hash01(i: np.ndarray, j: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice cell (splitmix-style mix)."""
    with np.errstate(over="ignore"):
        x = i.astype(np.int64).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        x ^= j.astype(np.int64).astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
        x ^= np.uint64(salt * 0x165667B19E3779F9 % 2**64)
        x ^= x >> np.uint64(33)
        x *= np.uint64(0xFF51AFD7ED558CCD)
        x ^= x >> np.uint64(33)
    return (x >> np.uint64(11)).astype(np.float64) / float(2**53)


def _value_noise(a: np.ndarray, b: np.ndarray, salt: int) -> np.ndarray:
    """Smooth noise in [0, 1] on lattice units (a, b): smoothstep blend of per-cell hashes."""
    ia, ib = np.floor(a), np.floor(b)
    fa, fb = a - ia, b - ib
    wa, wb = fa * fa * (3 - 2 * fa), fb * fb * (3 - 2 * fb)
    top = _hash01(ia, ib, salt) * (1 - wa) + _hash01(ia + 1, ib, salt) * wa
    bottom = _hash01(ia, ib + 1, salt) * (1 - wa) + _hash01(ia + 1, ib + 1, salt) * wa
    return top * (1 - wb) + bottom * wb


@dataclass(frozen=True)
class Texture:
    """Albedo pattern on a surface's 2-D coordinates.

    kind: checker | stripes | tiles (per-tile tone, grout lines) | blobs (noise blobs of two colours,
    smooth inside) | plain (smooth low-frequency gradient, no edges); scale: pattern period, metres;
    angle: rotation of the pattern in the surface, radians.
    """

    kind: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    scale: float
    angle: float
    salt: int

    def albedo(self, st: np.ndarray) -> np.ndarray:
        """st: (N, 2) surface coordinates, metres. Returns (N, 3) RGB albedo in [0, 1]."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        a = (c * st[:, 0] + s * st[:, 1]) / self.scale
        b = (c * st[:, 1] - s * st[:, 0]) / self.scale
        ca, cb = np.asarray(self.color_a), np.asarray(self.color_b)
        ia, ib = np.floor(a), np.floor(b)
        if self.kind == "checker":
            mix = (ia + ib) % 2
        elif self.kind == "stripes":
            mix = ia % 2
        elif self.kind == "tiles":
            grout = (a - ia < 0.08) | (b - ib < 0.08)
            tone = 0.7 + 0.6 * _hash01(ia, ib, self.salt)
            return np.where(grout[:, None], cb, np.clip(ca * tone[:, None], 0.0, 1.0))
        elif self.kind == "blobs":
            blob = _value_noise(a, b, self.salt) > 0.5
            shade = 0.85 + 0.3 * _value_noise(a / 3, b / 3, self.salt + 1)
            return np.clip(np.where(blob[:, None], cb, ca) * shade[:, None], 0.0, 1.0)
        elif self.kind == "plain":
            mix = _value_noise(a, b, self.salt)
        else:
            raise ValueError(f"unknown texture kind {self.kind!r}")
        return ca + (cb - ca) * mix[:, None]


# Pattern period range (metres) per texture kind.
TEXTURE_KINDS = {
    "checker": (0.2, 0.4),
    "stripes": (0.12, 0.25),
    "tiles": (0.3, 0.5),
    "blobs": (0.25, 0.5),
    "plain": (1.5, 2.5),
}


def draw_texture(rng: np.random.Generator, kind: str) -> Texture:
    """A texture of `kind` with colours, period, angle and noise salt drawn from rng."""
    hue, sat, val = rng.uniform(0, 1), rng.uniform(0.2, 0.8), rng.uniform(0.45, 0.95)
    a = colorsys.hsv_to_rgb(hue, sat, val)
    if kind == "plain":  # a gentle gradient between two close tones: a smooth, edge-free region
        b = colorsys.hsv_to_rgb(hue, sat, val * 0.75)
    else:  # contrasting hue and brightness, so Canny 30/60 sees the pattern
        b = colorsys.hsv_to_rgb(
            (hue + rng.uniform(0.25, 0.75)) % 1, rng.uniform(0.2, 0.8), val * 0.4
        )
    return Texture(
        kind,
        tuple(float(x) for x in a),
        tuple(float(x) for x in b),
        float(rng.uniform(*TEXTURE_KINDS[kind])),
        float(rng.uniform(0, math.pi)),
        int(rng.integers(2**31)),
    )
