"""Procedural textures: albedo as a function of planar surface coordinates.

A texture maps (N, 2) float surface coordinates in metres (along a face) to (N, 3) float32
albedo in [0, 1]. Textures are drawn at random from a few families (plain with grain,
stripes, checkers, tiles, wood, fabric noise, bricks) so that appearance varies across rooms
and a network cannot key on one look; a look other than classic (`scenes.synth.looks`) swaps
in families of its own (marble, hexagonal tiles, concrete, wallpaper motifs) and grades the
colours.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scenes.synth import looks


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
        elif k == "marble":
            # thin veins where a warped sine crosses zero
            n = fbm(q, p["size"], self.seed + 5, octaves=4)
            vein = np.exp(-((np.sin(2 * np.pi * (q[:, 0] / p["size"] + 2.5 * n)) / 0.12) ** 2))
            out = _mix(c0, c1, 0.85 * vein + 0.15 * grain)
        elif k == "hexagons":
            out = _hexagons(q, p["size"], c0, c1, grain, self.seed)
        elif k == "concrete":
            # blotches a few times the size across, and darker pits of the size
            pits = (value_noise(q, p["size"], self.seed + 9) > 0.8).astype(np.float32)
            out = _mix(c0, c0 * 0.55, 0.6 * fbm(q, p["size"] * 4, self.seed + 11) + 0.4 * pits)
        elif k == "motif":
            # a wallpaper: a disc in each cell of a staggered lattice, a ring around it
            size = p["size"]
            row = np.floor(q[:, 1] / size)
            x = q[:, 0] / size + 0.5 * (row % 2)
            local = np.stack([x - np.floor(x), q[:, 1] / size - row], axis=1) - 0.5
            r = np.linalg.norm(local, axis=1)
            ink = ((r < 0.18) | ((r > 0.3) & (r < 0.34))).astype(np.float32)
            out = _mix(c0, c1, 0.9 * ink + 0.1 * grain)
        else:
            raise ValueError(f"unknown texture kind {k!r}")
        return np.clip(out, 0.0, 1.0)


def _hexagons(q: np.ndarray, size: float, c0: np.ndarray, c1: np.ndarray, grain: np.ndarray,
              seed: int) -> np.ndarray:
    """Pointy-top hexagonal tiles of circumradius `size`, each a shade of c0, with grout of c1."""
    x, y = q[:, 0] / size, q[:, 1] / size
    # axial coordinates, rounded to the nearest hexagon in cube coordinates
    a, c = np.sqrt(3) / 3 * x - y / 3, 2 * y / 3
    b = -a - c
    ra, rb, rc = np.round(a), np.round(b), np.round(c)
    da, db, dc = np.abs(ra - a), np.abs(rb - b), np.abs(rc - c)
    fix_a = (da > db) & (da > dc)
    fix_c = ~fix_a & (dc > db)
    ra = np.where(fix_a, -rb - rc, ra)
    rc = np.where(fix_c, -ra - rb, rc)
    centre = np.stack([np.sqrt(3) * (ra + rc / 2), 1.5 * rc], axis=1)
    d = np.stack([x, y], axis=1) - centre
    normals = np.array([[np.cos(t), np.sin(t)] for t in np.radians([30.0, 90.0, 150.0])])
    edge = np.sqrt(3) / 2 - np.abs(d @ normals.T).max(axis=1)
    shade = _hash2(ra.astype(np.int64), rc.astype(np.int64), seed)
    out = _mix(c0, c0 * 0.7 + 0.3 * c1, 0.7 * shade + 0.3 * grain)
    out[edge * size < 0.015] = c1
    return out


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
    'paint' (painted furniture), 'poster', 'cardboard', 'metal', 'plastic'; in the current look
    (`scenes.synth.looks`)."""
    return looks.current().restyle(_classic_texture(rng, role), rng, role)


def _classic_texture(rng: np.random.Generator, role: str) -> Texture:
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
