"""Triangle-mesh primitives tessellated at a target edge length.

Every primitive is a `Part`: vertices (N, 3) float64 metres in the object's frame, faces
(M, 3) int64 wound so that the face normal points outwards (inwards for the room shell),
planar texture coordinates uv (N, 2) metres, and the albedo of each vertex (N, 3) float32.
Edges stay close to `spacing` (2 to 6 cm in the generator) so that meshes have the density of
a real scan.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenes.synth.textures import Texture


@dataclass
class Part:
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    albedo: np.ndarray | None = None

    def textured(self, texture: Texture) -> Part:
        self.albedo = texture(self.uv)
        return self

    def tinted(self, color: np.ndarray) -> Part:
        self.albedo = np.tile(np.asarray(color, dtype=np.float32), (len(self.vertices), 1))
        return self


def _grid_faces(n1: int, n2: int, offset: int = 0) -> np.ndarray:
    """Two triangles per cell of an (n1 + 1) x (n2 + 1) vertex grid, index i * (n2 + 1) + j,
    wound so that the normal is e1 x e2."""
    i, j = np.meshgrid(np.arange(n1), np.arange(n2), indexing="ij")
    a = (i * (n2 + 1) + j).ravel()
    b = ((i + 1) * (n2 + 1) + j).ravel()
    c = ((i + 1) * (n2 + 1) + j + 1).ravel()
    d = (i * (n2 + 1) + j + 1).ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]) + offset


def quad(origin: np.ndarray, e1: np.ndarray, e2: np.ndarray, spacing: float) -> Part:
    """Planar rectangle origin + s * e1 + t * e2 (s, t in [0, 1]); normal along e1 x e2."""
    origin, e1, e2 = (np.asarray(x, dtype=np.float64) for x in (origin, e1, e2))
    l1, l2 = np.linalg.norm(e1), np.linalg.norm(e2)
    n1, n2 = max(1, int(np.ceil(l1 / spacing))), max(1, int(np.ceil(l2 / spacing)))
    s, t = np.meshgrid(np.linspace(0, 1, n1 + 1), np.linspace(0, 1, n2 + 1), indexing="ij")
    verts = origin + s.reshape(-1, 1) * e1 + t.reshape(-1, 1) * e2
    uv = np.stack([verts @ (e1 / l1), verts @ (e2 / l2)], axis=1)
    return Part(verts, _grid_faces(n1, n2), uv)


def box(lo: np.ndarray, hi: np.ndarray, spacing: float, skip: tuple[str, ...] = ()) -> list[Part]:
    """Axis-aligned box [lo, hi] as up to six outward-facing quads; `skip` names faces to
    leave out ('-z' for a box standing on the floor, which nobody sees)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    dx, dy, dz = x1 - x0, y1 - y0, z1 - z0
    faces = {
        "+x": ((x1, y0, z0), (0, dy, 0), (0, 0, dz)),
        "-x": ((x0, y1, z0), (0, -dy, 0), (0, 0, dz)),
        "+y": ((x1, y1, z0), (-dx, 0, 0), (0, 0, dz)),
        "-y": ((x0, y0, z0), (dx, 0, 0), (0, 0, dz)),
        "+z": ((x0, y0, z1), (dx, 0, 0), (0, dy, 0)),
        "-z": ((x0, y1, z0), (dx, 0, 0), (0, -dy, 0)),
    }
    return [quad(np.array(o), np.array(a), np.array(b), spacing) for k, (o, a, b) in faces.items() if k not in skip]


def frustum(center: np.ndarray, r0: float, r1: float, z0: float, z1: float, spacing: float,
            caps: tuple[bool, bool] = (True, True)) -> list[Part]:
    """Vertical cylinder / cone frustum around `center` (x, y) from z0 (radius r0) to z1 (r1)."""
    cx, cy = center[0], center[1]
    rmax = max(r0, r1)
    n_around = max(8, int(np.ceil(2 * np.pi * rmax / spacing)))
    height = float(np.hypot(z1 - z0, r1 - r0))
    n_up = max(1, int(np.ceil(height / spacing)))
    theta = np.linspace(0, 2 * np.pi, n_around + 1)
    tz = np.linspace(0, 1, n_up + 1)
    th, tt = np.meshgrid(theta, tz, indexing="ij")
    r = r0 + (r1 - r0) * tt
    verts = np.stack([cx + r * np.cos(th), cy + r * np.sin(th), z0 + (z1 - z0) * tt], -1).reshape(-1, 3)
    uv = np.stack([(th * rmax).ravel(), (tt * height).ravel()], 1)
    parts = [Part(verts, _grid_faces(n_around, n_up), uv)]
    for is_top, (z, rad) in ((False, (z0, r0)), (True, (z1, r1))):
        if not caps[int(is_top)] or rad <= 1e-6:
            continue
        parts.append(_disk(np.array([cx, cy, z]), rad, n_around, spacing, up=is_top))
    return parts


def _disk(center: np.ndarray, radius: float, n_around: int, spacing: float, up: bool) -> Part:
    n_rings = max(1, int(np.ceil(radius / spacing)))
    theta = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    rings = np.linspace(0, radius, n_rings + 1)[1:]
    rr, th = np.meshgrid(rings, theta, indexing="ij")  # (rings, around)
    ring_pts = np.stack([center[0] + rr * np.cos(th), center[1] + rr * np.sin(th),
                         np.full_like(rr, center[2])], -1).reshape(-1, 3)
    verts = np.concatenate([center[None, :], ring_pts])
    faces = []
    k = np.arange(n_around)
    kn = (k + 1) % n_around
    faces.append(np.stack([np.zeros(n_around, dtype=np.int64), 1 + k, 1 + kn], 1))
    for ring in range(n_rings - 1):
        a, b = 1 + ring * n_around + k, 1 + ring * n_around + kn
        c, d = 1 + (ring + 1) * n_around + kn, 1 + (ring + 1) * n_around + k
        faces.append(np.stack([a, d, c], 1))
        faces.append(np.stack([a, c, b], 1))
    faces = np.concatenate(faces)
    if not up:
        faces = faces[:, ::-1].copy()
    return Part(verts, faces, verts[:, :2].copy())


def ellipsoid(center: np.ndarray, radii: np.ndarray, spacing: float,
              rng: np.random.Generator | None = None, bumpiness: float = 0.0) -> Part:
    """Ellipsoid with outward faces, optionally with random low-frequency bumps."""
    radii = np.asarray(radii, dtype=np.float64)
    n_lon = max(8, int(np.ceil(2 * np.pi * radii[:2].max() / spacing)))
    n_lat = max(4, int(np.ceil(np.pi * radii.max() / spacing)))
    lat = np.linspace(-np.pi / 2, np.pi / 2, n_lat + 1)[1:-1]
    lon = np.linspace(0, 2 * np.pi, n_lon + 1)
    lo, la = np.meshgrid(lon, lat, indexing="ij")  # (n_lon + 1, n_lat - 1)
    dirs = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], -1).reshape(-1, 3)
    dirs = np.concatenate([dirs, [[0, 0, -1.0]], [[0, 0, 1.0]]])
    scale = np.ones(len(dirs))
    if rng is not None and bumpiness > 0:
        freq = rng.normal(0, 2.0, (3, 3))
        phase = rng.uniform(0, 2 * np.pi, 3)
        scale = 1 + bumpiness * np.sin(dirs @ freq + phase).mean(axis=1)
    verts = np.asarray(center) + dirs * radii * scale[:, None]
    n_rows = n_lat - 1
    faces = [_grid_faces(n_lon, n_rows - 1)] if n_rows > 1 else []
    south, north = len(dirs) - 2, len(dirs) - 1
    i = np.arange(n_lon)
    faces.append(np.stack([np.full(n_lon, south), (i + 1) * n_rows, i * n_rows], 1))
    faces.append(np.stack([np.full(n_lon, north), i * n_rows + n_rows - 1, (i + 1) * n_rows + n_rows - 1], 1))
    uv = np.stack([np.arctan2(dirs[:, 1], dirs[:, 0]) * radii[:2].max(),
                   np.arcsin(np.clip(dirs[:, 2], -1, 1)) * radii[2]], 1)
    return Part(verts, np.concatenate(faces), uv)


def merge(parts: list[Part]) -> Part:
    """One part from many (vertex indices offset; albedo must be set on every part)."""
    offs = np.cumsum([0] + [len(p.vertices) for p in parts])[:-1]
    return Part(
        np.concatenate([p.vertices for p in parts]),
        np.concatenate([p.faces + o for p, o in zip(parts, offs, strict=True)]),
        np.concatenate([p.uv for p in parts]),
        np.concatenate([p.albedo for p in parts]).astype(np.float32),
    )


def rotation_z(yaw: float) -> np.ndarray:
    """(3, 3) rotation about +z by `yaw` radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) float32 area-weighted unit vertex normals following the face winding."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = np.zeros_like(vertices, dtype=np.float64)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return (vn / np.maximum(norm, 1e-12)).astype(np.float32)
