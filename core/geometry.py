"""The one geometry module: intrinsics, projection, back-projection, rigid transforms, points
on a mesh's surface, and the hierarchical image grid of GATs-Loc.

Used by the synthetic renderer, training labels, runtime routing and evaluation alike, so
that they cannot drift apart. Conventions:
- OpenCV camera axes: x right, y down, z forward; metres.
- `world_from_camera` (4, 4) maps camera points into the world (mesh) frame.
- Pixel (u, v): u along the width (column), v along the height (row); the centre of pixel
  (0, 0) is at (0.5, 0.5) in continuous image coordinates, so a point projecting to
  u = fx * x / z + cx lands in column floor(u).
- The grid is over the network input (NET_HEIGHT x NET_WIDTH = 288 x 512, landscape).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

NET_HEIGHT = 288
NET_WIDTH = 512
# (rows, cols) of the 7 grid levels: 1 cell, then 2 side by side, then each cell split 2x2.
LEVEL_SHAPES: tuple[tuple[int, int], ...] = ((1, 1), (1, 2), (2, 4), (4, 8), (8, 16), (16, 32), (32, 64))
LEVEL_DIMS: tuple[int, ...] = (256, 128, 128, 64, 64, 64, 64)
NUM_LEVELS = len(LEVEL_SHAPES)
DESCRIPTOR_DIM = sum(LEVEL_DIMS)  # 768


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of `width` x `height` pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def matrix(self) -> np.ndarray:
        """(3, 3) float64 K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera seen through an image resized to `width` x `height`."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height)

    def rotated_to_landscape(self) -> Intrinsics:
        """Intrinsics of the image rotated 90 degrees clockwise (np.rot90(img, k=-1)).

        A portrait pixel (u, v) goes to (u', v') = (H - v, u) in the rotated image, so the
        rotated camera's x axis is the old -y and its y axis the old x.
        """
        return Intrinsics(self.fy, self.fx, self.height - self.cy, self.cx, self.height, self.width)

    def validate(self) -> None:
        """Raise ValueError when the intrinsics are not usable."""
        vals = np.array([self.fx, self.fy, self.cx, self.cy], dtype=np.float64)
        if not np.all(np.isfinite(vals)):
            raise ValueError("intrinsics must be finite numbers")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError("focal lengths fx and fy must be positive")
        if self.width <= 0 or self.height <= 0:
            raise ValueError("image size must be positive")
        if not (0 <= self.cx <= self.width and 0 <= self.cy <= self.height):
            raise ValueError("principal point (cx, cy) must lie inside the image")

    @property
    def diagonal(self) -> float:
        return float(np.hypot(self.width, self.height))


# Camera frame of the landscape image: rotated_camera_from_portrait_camera, for points.
# Portrait camera (x, y, z) -> rotated camera (-y, x, z).
ROTATED_FROM_PORTRAIT = np.array(
    [[0.0, -1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def invert_rigid(a_from_b: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform, b_from_a."""
    rot, t = a_from_b[:3, :3], a_from_b[:3, 3]
    out = np.eye(4, dtype=np.float64)
    out[:3, :3] = rot.T
    out[:3, 3] = -rot.T @ t
    return out


def transform_points(dst_from_src: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points; keeps the dtype of `points`."""
    rot = dst_from_src[:3, :3].astype(points.dtype, copy=False)
    t = dst_from_src[:3, 3].astype(points.dtype, copy=False)
    out: np.ndarray = points @ rot.T + t
    return out


def orthonormalize(rotation: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD) to a (3, 3) matrix."""
    u, _, vt = np.linalg.svd(rotation)
    r: np.ndarray = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    return r


def rigid_pose(pose: np.ndarray, tolerance: float, max_translation: float = 1e5) -> tuple[np.ndarray | None, str]:
    """A client's 4x4 camera-to-world as a rigid pose: (pose with its rotation orthonormalised
    and its last row exact, '') when it is one within `tolerance`, else (None, what is wrong)."""
    pose = np.asarray(pose, np.float64)
    if pose.shape != (4, 4):
        return None, f"must be a 4x4 camera-to-world pose, got shape {list(pose.shape)}"
    if not np.all(np.isfinite(pose)):
        return None, "has non-finite values"
    rot = pose[:3, :3]
    if (np.abs(rot.T @ rot - np.eye(3)).max() > tolerance or np.linalg.det(rot) < 0
            or np.abs(pose[3] - [0.0, 0.0, 0.0, 1.0]).max() > tolerance):
        return None, "must be a rigid motion: an orthonormal rotation with determinant 1 and a last row of [0, 0, 0, 1]"
    if np.abs(pose[:3, 3]).max() > max_translation:
        return None, f"has a translation beyond {max_translation:g} m; poses are in metres"
    out = pose.copy()
    out[:3, :3] = orthonormalize(rot)
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out, ""


def project(points_camera: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) camera-frame points. Returns uv (N, 2) float and z (N,).

    Points with z <= 0 get uv = nan.
    """
    z = points_camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        safe_z = np.where(z > 1e-9, z, np.nan)
        u = intr.fx * points_camera[:, 0] / safe_z + intr.cx
        v = intr.fy * points_camera[:, 1] / safe_z + intr.cy
    return np.stack([u, v], axis=1), z


def in_image(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N,) bool: uv inside [0, width) x [0, height); nan is outside."""
    with np.errstate(invalid="ignore"):
        return (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)


def pixel_axes(intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(W,) x and (H,) y float32 of the camera-frame directions with z = 1 through the pixel
    centres of each column and row."""
    u = (np.arange(intr.width, dtype=np.float32) + 0.5 - intr.cx) / intr.fx
    v = (np.arange(intr.height, dtype=np.float32) + 0.5 - intr.cy) / intr.fy
    return u, v


def pixel_rays(intr: Intrinsics) -> np.ndarray:
    """(H, W, 3) float32 camera-frame directions with z = 1 through each pixel centre."""
    u, v = pixel_axes(intr)
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv, np.ones_like(uu)], axis=-1)


def resize_nearest(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """(h, w, ...) -> (height, width, ...) by nearest pixel centre (no blending of depths); the
    image itself when it has that size already."""
    h, w = image.shape[:2]
    if (w, h) == (width, height):
        return image
    rows = np.minimum(((np.arange(height) + 0.5) * h / height).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * w / width).astype(np.int64), w - 1)
    out: np.ndarray = image[rows[:, None], cols[None, :]]
    return out


def backproject_depth(depth: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a (H, W) metric z-depth map (0 = invalid).

    Returns points (M, 3) float32 in the camera frame and the (H, W) bool mask of valid pixels.
    """
    valid = np.isfinite(depth) & (depth > 0)
    rows, cols = np.nonzero(valid)
    z = depth[rows, cols].astype(np.float32)
    # the rays of the valid pixels only, one coordinate at a time
    u, v = pixel_axes(intr)
    pts = np.empty((len(z), 3), np.float32)
    np.multiply(u[cols], z, out=pts[:, 0])
    np.multiply(v[rows], z, out=pts[:, 1])
    pts[:, 2] = z
    return pts, valid


def backproject_pixels(uv: np.ndarray, z: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(N, 2) continuous pixel positions with z-depth (N,) -> (N, 3) camera points."""
    x = (uv[:, 0] - intr.cx) / intr.fx * z
    y = (uv[:, 1] - intr.cy) / intr.fy * z
    return np.stack([x, y, z], axis=1)


def sample_depth(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest-pixel depth at continuous positions uv (N, 2); 0 outside the image."""
    h, w = depth.shape
    col = np.floor(uv[:, 0]).astype(np.int64)
    row = np.floor(uv[:, 1]).astype(np.int64)
    ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.zeros(len(uv), dtype=np.float32)
    out[ok] = depth[row[ok], col[ok]]
    return out


# ---------------------------------------------------------------- hierarchical grid


def cell_of_pixel(uv: np.ndarray, level: int, width: int = NET_WIDTH, height: int = NET_HEIGHT) -> np.ndarray:
    """(N,) int64 flat cell index (row * cols + col) at `level` of pixel positions uv (N, 2)
    in an image of `width` x `height`; positions must be inside the image."""
    rows, cols = LEVEL_SHAPES[level]
    col = np.clip(np.floor(uv[:, 0] * cols / width), 0, cols - 1).astype(np.int64)
    row = np.clip(np.floor(uv[:, 1] * rows / height), 0, rows - 1).astype(np.int64)
    return np.asarray(row * cols + col)


def cell_offset(uv: np.ndarray, width: int = NET_WIDTH, height: int = NET_HEIGHT) -> np.ndarray:
    """(N, 2) position inside the finest cell, each in [0, 1): (x along width, y along height)."""
    rows, cols = LEVEL_SHAPES[-1]
    gx = uv[:, 0] * cols / width
    gy = uv[:, 1] * rows / height
    off = np.stack([gx - np.floor(gx), gy - np.floor(gy)], axis=1)
    return np.asarray(np.clip(off, 0.0, 1.0 - 1e-6))


def pixel_of_cell(cell: np.ndarray, offset: np.ndarray, level: int = NUM_LEVELS - 1,
                  width: int = NET_WIDTH, height: int = NET_HEIGHT) -> np.ndarray:
    """Inverse of cell_of_pixel + cell_offset: (N,) cells and (N, 2) offsets -> (N, 2) uv."""
    rows, cols = LEVEL_SHAPES[level]
    row, col = np.divmod(cell, cols)
    u = (col + offset[:, 0]) * width / cols
    v = (row + offset[:, 1]) * height / rows
    return np.stack([u, v], axis=1)


def parent_cell(cell: np.ndarray, level: int) -> np.ndarray:
    """Flat index at level-1 of the parent of flat `cell` at `level` (level >= 1)."""
    rows, cols = LEVEL_SHAPES[level]
    prows, pcols = LEVEL_SHAPES[level - 1]
    row, col = np.divmod(cell, cols)
    parent: np.ndarray = (row * prows // rows) * pcols + (col * pcols // cols)
    return parent


@functools.cache
def children_table(level: int) -> np.ndarray:
    """(cells at level, k) int64: the flat indices at level+1 of each cell's children,
    in a fixed order (k = 2 for level 0, else 4). Made once per level and read-only: routing
    asks for it at every level of every request."""
    rows, cols = LEVEL_SHAPES[level]
    crows, ccols = LEVEL_SHAPES[level + 1]
    fr, fc = crows // rows, ccols // cols
    table = np.empty((rows * cols, fr * fc), dtype=np.int64)
    for r in range(rows):
        for c in range(cols):
            kids = [(r * fr + i) * ccols + (c * fc + j) for i in range(fr) for j in range(fc)]
            table[r * cols + c] = kids
    table.flags.writeable = False
    return table


def level_slices() -> list[slice]:
    """Slices of the 768-wide vertex descriptor belonging to each level."""
    out, start = [], 0
    for d in LEVEL_DIMS:
        out.append(slice(start, start + d))
        start += d
    return out


def axis_rotation(axis: int, angle: float) -> np.ndarray:
    """(3, 3) rotation by angle (radians) about coordinate axis 0, 1 or 2 (x, y, z)."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def rotation_error_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    """Angle of r_a^T r_b in degrees."""
    cos = (np.trace(r_a.T @ r_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def look_along(eyes: np.ndarray, forward: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Many look_at at once: eyes (N, 3), unit viewing directions forward (N, 3), one up (3,)
    -> (N, 4, 4) world_from_camera. A direction parallel to up takes the world x axis as its
    second vector, as look_at does."""
    z = forward / np.linalg.norm(forward, axis=1, keepdims=True)
    x = np.cross(z, np.asarray(up, np.float64)[None])
    degenerate = np.linalg.norm(x, axis=1) < 1e-6
    x[degenerate] = np.cross(z[degenerate], np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    out = np.tile(np.eye(4), (len(z), 1, 1))
    out[:, :3, 0], out[:, :3, 1], out[:, :3, 2], out[:, :3, 3] = x, np.cross(z, x), z, eyes
    return out


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """world_from_camera (4, 4) of an OpenCV camera at `eye` looking at `target`, with the
    image's up (-y) as close to `up` as possible."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x, y, z, eye
    return out


# Quasi-random points in the unit square (Roberts' R2 sequence): well spread for any count, no
# random state, so that every worker derives the same points from a stored record.
_R2 = (0.7548776662466927, 0.5698402909980532)


def surface_samples(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None, spacing: float,
                    max_points: int = 400_000) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Points inside the faces that are large for `spacing`, so that a coarse mesh's surface is
    as densely present as a fine one's: a face of area A gets floor(A / spacing**2) points, so
    a mesh whose faces are all smaller than spacing**2 gets none.

    vertices: (N, 3); faces: (M, 3); colors: (N, 3) 0-255 or None. Returns points (K, 3) float64,
    their unit face normals (K, 3) float64 (oriented as vertex_normals) and colours (K, 3)
    float32 interpolated from the face's vertices (None without colors). Deterministic; with
    more than max_points the spacing widens until they fit.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    double_area = np.linalg.norm(cross, axis=1)
    area = 0.5 * double_area
    total = float(area[area >= spacing ** 2].sum()) / spacing ** 2
    if total > max_points:
        spacing *= float(np.sqrt(total / max_points)) * 1.01
    counts = np.floor(area / spacing ** 2 * (1.0 + 1e-9)).astype(np.int64)   # 1 m^2 / 0.05^2 is 400, not 399.99
    counts[~np.isfinite(area)] = 0
    k = int(counts.sum())
    if k == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), None if colors is None else np.zeros((0, 3), np.float32)
    face = np.repeat(np.arange(len(f)), counts)
    first = np.cumsum(counts) - counts
    n = np.arange(k) - first[face] + 1                       # 1-based index within the face
    u = np.modf(0.5 + n * _R2[0])[0]
    w = np.modf(0.5 + n * _R2[1])[0]
    fold = u + w > 1.0                                        # the square's other half, mirrored in
    u, w = np.where(fold, 1.0 - u, u), np.where(fold, 1.0 - w, w)
    bary = np.stack([1.0 - u - w, u, w], axis=1)             # weights of the face's vertices a, b, c
    points = bary[:, :1] * a[face] + bary[:, 1:2] * b[face] + bary[:, 2:] * c[face]
    normals = cross[face] / double_area[face][:, None]
    if colors is None:
        return points, normals, None
    col = np.asarray(colors, dtype=np.float32)[f[face]]      # (K, 3 vertices, 3 channels)
    return points, normals, np.einsum("kv,kvc->kc", bary.astype(np.float32), col)
