"""Procedural textures: albedo as a function of planar surface coordinates.

A texture maps (N, 2) float surface coordinates in metres (along a face) to (N, 3) float32
albedo in [0, 1]. Textures are drawn at random from a few families (plain with grain,
stripes, checkers, tiles, wood, fabric noise, bricks) so that appearance varies across rooms
and a network cannot key on one look.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _hash2(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Uniform [0, 1) pseudo-random value per integer lattice point (vectorised)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (seed * 83492791 + 12345)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float32) / 65536.0


def value_noise(uv: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """(N,) smooth value noise in [0, 1) of (N, 2) coordinates with feature size `scale` metres."""
    p = uv / scale
    i = np.floor(p)
    f = p - i
    f = f * f * (3.0 - 2.0 * f)
    ix, iy = i[:, 0].astype(np.int64), i[:, 1].astype(np.int64)
    a = _hash2(ix, iy, seed)
    b = _hash2(ix + 1, iy, seed)
    c = _hash2(ix, iy + 1, seed)
    d = _hash2(ix + 1, iy + 1, seed)
    fx, fy = f[:, 0], f[:, 1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def fbm(uv: np.ndarray, scale: float, seed: int, octaves: int = 3) -> np.ndarray:
    """(N,) fractal noise in about [0, 1)."""
    out = np.zeros(len(uv), dtype=np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        out += amp * value_noise(uv, scale / (2 ** o), seed + 101 * o)
        total += amp
        amp *= 0.5
    return out / total


def _mix(c0: np.ndarray, c1: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)[:, None]
    return (c0[None, :] * (1.0 - t) + c1[None, :] * t).astype(np.float32)


@dataclass
class Texture:
    """A procedural texture: `kind` picks the pattern, `colors` (2, 3) its two colours,
    `params` its sizes (metres) and angle (radians)."""

    kind: str
    colors: np.ndarray
    params: dict = field(default_factory=dict)
    seed: int = 0

    def __call__(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) metres -> (N, 3) float32 albedo in [0, 1]."""
        uv = np.asarray(uv, dtype=np.float64)
        c0, c1 = self.colors[0].astype(np.float32), self.colors[1].astype(np.float32)
        p = self.params
        ang = p.get("angle", 0.0)
        rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        q = uv @ rot.T + p.get("offset", 0.0)
        grain = fbm(q, p.get("grain", 0.3), self.seed)
        k = self.kind
        if k == "plain":
            out = _mix(c0, c1, 0.35 * grain)
        elif k == "stripes":
            s = (np.floor(q[:, 0] / p["size"]) % 2).astype(np.float32)
            out = _mix(c0, c1, s * 0.85 + 0.15 * grain)
        elif k == "checker":
            s = ((np.floor(q[:, 0] / p["size"]) + np.floor(q[:, 1] / p["size"])) % 2).astype(np.float32)
            out = _mix(c0, c1, s * 0.85 + 0.15 * grain)
        elif k == "tiles":
            size = p["size"]
            cell = np.floor(q / size)
            local = q / size - cell
            tile_var = _hash2(cell[:, 0].astype(np.int64), cell[:, 1].astype(np.int64), self.seed)
            grout = (np.minimum(local, 1.0 - local).min(axis=1) * size) < p.get("grout", 0.012)
            out = _mix(c0, c0 * 0.75 + 0.25 * c1, tile_var * 0.6 + 0.2 * grain)
            out[grout] = c1 * 0.6 + 0.4
        elif k == "bricks":
            bw, bh = p["size"], p["size"] * 0.45
            row = np.floor(q[:, 1] / bh)
            x = q[:, 0] / bw + 0.5 * (row % 2)
            cell_x = np.floor(x)
            lx, ly = x - cell_x, q[:, 1] / bh - row
            var = _hash2(cell_x.astype(np.int64), row.astype(np.int64), self.seed)
            mortar = (np.minimum(lx, 1 - lx) * bw < 0.012) | (np.minimum(ly, 1 - ly) * bh < 0.012)
            out = _mix(c0, c0 * 0.7, var * 0.8 + 0.2 * grain)
            out[mortar] = c1
        elif k == "wood":
            warp = fbm(q * np.array([1.0, 4.0]), 0.4, self.seed + 7) * p.get("warp", 0.08)
            rings = 0.5 + 0.5 * np.sin(2 * np.pi * (q[:, 1] + warp) / p["size"])
            out = _mix(c0, c1, 0.7 * rings ** 2 + 0.3 * grain)
        elif k == "fabric":
            n = fbm(q, p.get("size", 0.15), self.seed + 3, octaves=4)
            out = _mix(c0, c1, (n - 0.25) * 1.6)
        else:
            raise ValueError(f"unknown texture kind {k!r}")
        return np.clip(out, 0.0, 1.0)


# Palettes keep the colours plausible for indoor surfaces while varying them widely.
WALL_TONES = np.array([[0.92, 0.9, 0.85], [0.85, 0.88, 0.9], [0.9, 0.82, 0.72], [0.75, 0.82, 0.74],
                       [0.95, 0.95, 0.95], [0.7, 0.72, 0.8], [0.88, 0.76, 0.7], [0.6, 0.65, 0.6]])
WOOD_TONES = np.array([[0.55, 0.37, 0.2], [0.7, 0.5, 0.3], [0.4, 0.25, 0.14], [0.8, 0.65, 0.45],
                       [0.3, 0.2, 0.12], [0.65, 0.45, 0.35]])


def random_color(rng: np.random.Generator, saturation: tuple[float, float] = (0.1, 0.8),
                 value: tuple[float, float] = (0.2, 0.95)) -> np.ndarray:
    """(3,) float32 colour from a random hue, saturation and value."""
    h = rng.uniform(0, 1)
    s = rng.uniform(*saturation)
    v = rng.uniform(*value)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    rgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return rgb.astype(np.float32)


def random_texture(rng: np.random.Generator, role: str) -> Texture:
    """A random texture for a surface role: 'wall', 'floor', 'ceiling', 'wood', 'fabric',
    'paint' (painted furniture), 'poster', 'cardboard', 'metal', 'plastic'."""
    seed = int(rng.integers(0, 2**31 - 1))
    jitter = lambda c, a=0.06: np.clip(c + rng.normal(0, a, 3), 0, 1).astype(np.float32)  # noqa: E731
    if role == "wall":
        base = jitter(WALL_TONES[rng.integers(len(WALL_TONES))])
        kind = rng.choice(["plain", "plain", "stripes", "bricks", "fabric"], p=[0.35, 0.15, 0.2, 0.15, 0.15])
        other = jitter(base * rng.uniform(0.7, 0.95)) if kind != "bricks" else jitter(np.array([0.85, 0.85, 0.82]))
        if kind == "bricks":
            base = jitter(np.array([0.62, 0.3, 0.22]) if rng.random() < 0.6 else base)
        params = {"size": float(rng.uniform(0.08, 0.3)), "angle": float(rng.choice([0.0, np.pi / 2])),
                  "grain": float(rng.uniform(0.1, 0.6))}
        if kind == "bricks":
            params["size"] = float(rng.uniform(0.2, 0.3))
            params["angle"] = 0.0
        return Texture(str(kind), np.stack([base, other]), params, seed)
    if role == "floor":
        kind = rng.choice(["wood", "tiles", "checker", "fabric", "plain"], p=[0.35, 0.3, 0.1, 0.15, 0.1])
        if kind == "wood":
            base = jitter(WOOD_TONES[rng.integers(len(WOOD_TONES))])
            return Texture("wood", np.stack([base, base * 0.7]), {"size": float(rng.uniform(0.05, 0.15)),
                           "angle": float(rng.uniform(0, np.pi)), "grain": 0.2}, seed)
        base = random_color(rng, (0.0, 0.5), (0.3, 0.9))
        other = random_color(rng, (0.0, 0.5), (0.1, 0.9))
        return Texture(str(kind), np.stack([base, other]), {"size": float(rng.uniform(0.2, 0.6)),
                       "angle": float(rng.uniform(0, np.pi / 2)), "grain": 0.3}, seed)
    if role == "ceiling":
        base = jitter(np.array([0.93, 0.93, 0.9]), 0.03)
        kind = "tiles" if rng.random() < 0.3 else "plain"
        return Texture(kind, np.stack([base, base * 0.8]), {"size": float(rng.uniform(0.5, 0.7)), "grain": 0.5}, seed)
    if role == "wood":
        base = jitter(WOOD_TONES[rng.integers(len(WOOD_TONES))])
        return Texture("wood", np.stack([base, base * rng.uniform(0.55, 0.8)]),
                       {"size": float(rng.uniform(0.03, 0.12)), "angle": float(rng.choice([0.0, np.pi / 2])),
                        "grain": 0.15, "warp": float(rng.uniform(0.02, 0.15))}, seed)
    if role == "fabric":
        base = random_color(rng, (0.2, 0.8), (0.25, 0.85))
        kind = rng.choice(["fabric", "stripes", "checker"], p=[0.6, 0.2, 0.2])
        return Texture(str(kind), np.stack([base, jitter(base * 0.7, 0.1)]),
                       {"size": float(rng.uniform(0.04, 0.2)), "angle": float(rng.uniform(0, np.pi)),
                        "grain": 0.1}, seed)
    if role == "poster":
        c0, c1 = random_color(rng, (0.3, 1.0)), random_color(rng, (0.3, 1.0))
        kind = rng.choice(["stripes", "checker", "fabric", "tiles"])
        return Texture(str(kind), np.stack([c0, c1]), {"size": float(rng.uniform(0.05, 0.2)),
                       "angle": float(rng.uniform(0, np.pi)), "grain": 0.1}, seed)
    if role == "cardboard":
        base = jitter(np.array([0.72, 0.56, 0.38]), 0.05)
        return Texture("fabric", np.stack([base, base * 0.85]), {"size": 0.1}, seed)
    if role == "metal":
        base = jitter(np.array([0.6, 0.6, 0.62]) * rng.uniform(0.4, 1.3), 0.03)
        return Texture("plain", np.stack([base, base * 0.8]), {"grain": 0.05}, seed)
    # 'paint' and 'plastic': saturated or neutral colours with a light grain
    base = random_color(rng, (0.0, 0.9), (0.15, 0.95))
    kind = "plain" if rng.random() < 0.7 else "stripes"
    return Texture(kind, np.stack([base, jitter(base * 0.8)]), {"size": float(rng.uniform(0.03, 0.1)),
                   "grain": float(rng.uniform(0.05, 0.3))}, seed)
