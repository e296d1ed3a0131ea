"""The view index of a registered scene: small depth + colour renders of the mesh from a few
thousand virtual poses, made once at registration.

A query is compared with these thumbnails to find the views it most resembles (a level-0 gate
that needs no training and transfers to any mesh); their poses seed the ICP that gives the
answer (`methods.views.retrieve`). All views use one canonical camera
(`VIEW_INTRINSICS`, 72 x 57 degrees), wider than the usual depth cameras, so one index serves
queries of any intrinsics: a query is resampled into the canonical camera, and the canonical
pixels it does not cover are left out of the comparison.

The renders are ray cast in batches of many views (one open3d call each), which is what keeps
a few thousand views cheap enough to render at registration.
"""
from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import overload

import numpy as np
from scipy.spatial import cKDTree

from core.geometry import Intrinsics, look_along, pixel_rays
from core.icp import voxel_downsample
from core.render import MeshRenderer

THUMB_WIDTH, THUMB_HEIGHT = 32, 24
VIEW_INTRINSICS = Intrinsics(22.0, 22.0, 16.0, 12.0, THUMB_WIDTH, THUMB_HEIGHT)
COARSE_FACTOR = 4           # the first retrieval pass compares 8 x 6 thumbnails


@dataclass
class ViewIndexConfig:
    """positions x yaws x pitches candidate views (those that see too little are dropped);
    heights in metres above the floor along the scene's up direction."""

    positions: int = 160
    # eyes per square metre of the free floor, where that makes more than `positions`, and at
    # most max_positions (0: a fixed count). Off by default (the `by-area` preset sets it): on
    # the generated halls it placed no more frames right than 160 eyes did, at twice the
    # registration time and three times the views (docs/results.md)
    positions_per_m2: float = 0.0
    max_positions: int = 800
    yaws: int = 16
    pitches_deg: tuple[float, ...] = (-30.0, -12.0, 8.0)
    height_range: tuple[float, float] = (0.8, 1.8)
    min_clearance: float = 0.3
    # the centres of a scan's cameras (`Registration.scan_poses`), one per cube of this side
    # (metres) and at most `positions` of them, are eyes too: where cameras are known to go
    scan_eye_spacing: float = 0.25
    min_valid: float = 0.6      # fraction of a view's pixels that must hit the mesh
    batch_views: int = 256      # views per ray-casting call
    seed: int = 0


@dataclass
class ViewIndex:
    """world_from_camera: (V, 4, 4) float32; depth: (V, P) float16 metres (0 = no surface),
    P = THUMB_HEIGHT * THUMB_WIDTH row-major; color: (V, P, 3) int8, each view's colour
    normalised per channel (zero mean, unit std over its valid pixels) times 32."""

    world_from_camera: np.ndarray
    depth: np.ndarray
    color: np.ndarray

    def __len__(self) -> int:
        return len(self.world_from_camera)

    @property
    def nbytes(self) -> int:
        return int(self.world_from_camera.nbytes + self.depth.nbytes + self.color.nbytes)

    def arrays(self) -> dict[str, np.ndarray]:
        return {"view_poses": self.world_from_camera, "view_depth": self.depth, "view_color": self.color}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> ViewIndex:
        return cls(arrays["view_poses"], arrays["view_depth"], arrays["view_color"])

    @classmethod
    def empty(cls) -> ViewIndex:
        p = THUMB_WIDTH * THUMB_HEIGHT
        return cls(np.zeros((0, 4, 4), np.float32), np.zeros((0, p), np.float16), np.zeros((0, p, 3), np.int8))


COLOR_SCALE = 32.0


def normalised_color(color: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(..., P, 3) float colours -> float32, normalised per image and channel over `valid`
    (..., P) pixels and 0 elsewhere: a global change of light level or white balance matters
    less."""
    c = np.asarray(color, np.float32)
    w = valid.astype(np.float32)[..., None]
    n = np.maximum(w.sum(axis=-2, keepdims=True), 1.0)
    cw = c * w
    mean = cw.sum(axis=-2, keepdims=True) / n
    var = np.maximum((cw * c).sum(axis=-2, keepdims=True) / n - mean * mean, 0.0)
    out: np.ndarray = c - mean
    out *= w / (np.sqrt(var) + 1.0)
    return out


@overload
def box_down(depth: np.ndarray, color: np.ndarray, factor: int, height: int, width: int
             ) -> tuple[np.ndarray, np.ndarray]: ...


@overload
def box_down(depth: np.ndarray, color: None, factor: int, height: int, width: int) -> tuple[np.ndarray, None]: ...


def box_down(depth: np.ndarray, color: np.ndarray | None, factor: int, height: int, width: int
             ) -> tuple[np.ndarray, np.ndarray | None]:
    """(B, height*factor, width*factor) depth (0 = none) and optional (..., 3) colour -> the
    (B, height*width) mean over each factor x factor block of its valid pixels; depth 0 where
    fewer than half are valid.

    The block sums are products with a 0/1 pooling matrix, which run far faster than sums over
    a 6-d reshape (the same values up to float rounding)."""
    b = len(depth)
    d = np.asarray(depth, np.float32).reshape(b, -1)
    valid = (d > 0).astype(np.float32)
    if factor == 1:   # every block is one pixel: the mean is the pixel, without an identity product
        cmean = None if color is None else np.asarray(color, np.float32).reshape(b, -1, 3) * valid[..., None]
        return np.where(valid > 0, d, 0.0).astype(np.float32), cmean
    pool = _pool_matrix(factor, height, width)
    vsum = valid @ pool
    dsum = (d * valid) @ pool
    dmean = np.where(vsum >= 0.5 * factor * factor, dsum / np.maximum(vsum, 1e-6), 0.0).astype(np.float32)
    cmean = None
    if color is not None:
        c = np.asarray(color, np.float32).reshape(b, -1, 3)
        inv = 1.0 / np.maximum(vsum, 1e-6)
        cmean = np.stack([((c[..., k] * valid) @ pool) * inv for k in range(3)], axis=2)
    return dmean, cmean


@functools.lru_cache(maxsize=8)
def _pool_matrix(factor: int, height: int, width: int) -> np.ndarray:
    """(height*factor * width*factor, height*width) float32, read-only and made once per shape:
    1 where a fine pixel (row-major) falls in a coarse block (row-major)."""
    rows = np.arange(height * factor) // factor
    cols = np.arange(width * factor) // factor
    block = (rows[:, None] * width + cols[None, :]).reshape(-1)
    pool = np.zeros((block.size, height * width), np.float32)
    pool[np.arange(block.size), block] = 1.0
    pool.flags.writeable = False
    return pool


def render_views(renderer: MeshRenderer, poses: np.ndarray, batch: int = 256,
                 progress: Callable[[float], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(V, P) float32 z-depth (0 = miss) and (V, P, 3) float32 colour thumbnails of `poses`
    (V, 4, 4) world_from_camera in the canonical view camera, cast `batch` views at a time.
    Each thumbnail pixel is one ray through its centre. progress: called with the fraction of
    views cast after each batch."""
    rays_cam = pixel_rays(VIEW_INTRINSICS).reshape(-1, 3)            # z = 1
    depths, colors = [], []
    for start in range(0, len(poses), batch):
        chunk = np.asarray(poses[start:start + batch], np.float32)
        d, c = renderer.cast_many(chunk, rays_cam)
        d = d.reshape(len(chunk), THUMB_HEIGHT, THUMB_WIDTH)
        c = c.reshape(len(chunk), THUMB_HEIGHT, THUMB_WIDTH, 3)
        dd, cc = box_down(d, c, 1, THUMB_HEIGHT, THUMB_WIDTH)   # factor 1: 0 colour where no depth
        depths.append(dd)
        colors.append(cc)
        if progress is not None:
            progress((start + len(chunk)) / len(poses))
    p = THUMB_WIDTH * THUMB_HEIGHT
    if not depths:
        return np.zeros((0, p), np.float32), np.zeros((0, p, 3), np.float32)
    return np.concatenate(depths), np.concatenate(colors)


def up_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u = np.asarray(up, np.float64)
    u = u / np.linalg.norm(u)
    helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1), u


def virtual_poses(vertices: np.ndarray, up: np.ndarray, renderer: MeshRenderer, positions: int, yaws: int,
                  pitches_deg: tuple[float, ...], height_range: tuple[float, float], margin: float = 1.0,
                  min_clearance: float = 0.3, seed: int = 0, extra_eyes: np.ndarray | None = None,
                  per_m2: float = 0.0, max_positions: int = 0) -> np.ndarray:
    """(P, 4, 4) world_from_camera of virtual views of a mesh: `positions` camera centres x
    `yaws` headings x the pitches (degrees), eye-major, after the `extra_eyes` (E, 3) given
    (taken as they are). Shared by the view index and the render-and-retrieve baseline.

    Positions: uniform in the horizontal extent of the mesh plus a margin, height above the
    floor (1st percentile along up) in height_range, at least min_clearance from every
    vertex. A closed room (most positions inside its extent see the mesh in all 8 horizontal
    directions) keeps only enclosed positions; an open scan, seen from outside like 7-Scenes,
    keeps those that see it in at least 3 directions. With per_m2, the count is per_m2 eyes
    per square metre of the floor where an eye may go (estimated from a sample), when that is
    more than `positions`, and at most max_positions (0: no bound)."""
    rng = np.random.default_rng(seed)
    e1, e2, u = up_basis(up)
    v = np.asarray(vertices, np.float64)
    h = v @ u
    floor, ceiling = np.percentile(h, 1), np.percentile(h, 99)
    a, b = v @ e1, v @ e2
    inner_lo = np.array([np.percentile(a, 2), np.percentile(b, 2)])
    inner_hi = np.array([np.percentile(a, 98), np.percentile(b, 98)])
    tree = cKDTree(v)
    dirs = np.stack([np.cos(t) * e1 + np.sin(t) * e2 for t in np.linspace(0, 2 * np.pi, 8, endpoint=False)])
    probe = rng.uniform(inner_lo, inner_hi, (200, 2))
    probe = probe[:, :1] * e1 + probe[:, 1:] * e2 + (floor + np.mean(height_range)) * u
    closed = renderer.ray_hits(probe, dirs).all(axis=1).mean() >= 0.5
    need_hits = 8 if closed else 3
    lo, hi = (inner_lo, inner_hi) if closed else (inner_lo - margin, inner_hi + margin)

    def usable(cand: np.ndarray) -> np.ndarray:
        """The candidate eyes (N, 3) clear of the mesh that see enough of it."""
        dist, _ = tree.query(cand, k=1)
        clear: np.ndarray = cand[dist >= min_clearance]
        return clear[renderer.ray_hits(clear, dirs).sum(axis=1) >= need_hits] if len(clear) else clear

    if per_m2 > 0:
        # a sample of its own, so that the eyes drawn below are those of a fixed count
        sample = np.random.default_rng([seed, 1]).uniform(lo, hi, (400, 2))
        sample = sample[:, :1] * e1 + sample[:, 1:] * e2 + (floor + np.mean(height_range)) * u
        free_m2 = float(np.prod(hi - lo)) * len(usable(sample)) / len(sample)
        wanted = int(round(per_m2 * free_m2))
        positions = max(positions, min(max_positions, wanted) if max_positions > 0 else wanted)
    eyes: list[np.ndarray] = []
    for _ in range(50):
        n = 4 * positions
        ab = rng.uniform(lo, hi, (n, 2))
        hh = floor + rng.uniform(*height_range, n)
        hh = np.minimum(hh, ceiling - 0.2)
        eyes.extend(usable(ab[:, :1] * e1 + ab[:, 1:] * e2 + hh[:, None] * u))
        if len(eyes) >= positions:
            break
    eyes_arr = np.asarray(eyes[: positions]).reshape(-1, 3)
    if extra_eyes is not None and len(extra_eyes):
        eyes_arr = np.concatenate([np.asarray(extra_eyes, np.float64).reshape(-1, 3), eyes_arr])
    yaw = np.linspace(0, 2 * np.pi, yaws, endpoint=False)
    pitch = np.radians(np.asarray(pitches_deg, np.float64))
    horiz = np.cos(yaw)[:, None] * e1 + np.sin(yaw)[:, None] * e2                      # (Y, 3)
    fwd = np.cos(pitch)[None, :, None] * horiz[:, None] + np.sin(pitch)[None, :, None] * u  # (Y, P, 3)
    n_dir = len(yaw) * len(pitch)
    # eye-major, then yaw, then pitch: pose index (eye * yaws + yaw) * pitches + pitch
    return look_along(np.repeat(eyes_arr, n_dir, axis=0), np.tile(fwd.reshape(-1, 3), (len(eyes_arr), 1)), u)


def scan_eyes(scan_poses: np.ndarray | None, spacing: float, most: int, seed: int = 0) -> np.ndarray:
    """(E, 3) centres of a scan's cameras (S, 4, 4), one per cube of side `spacing` (the
    first), at most `most` of them (a random subset); (0, 3) without a scan or a spacing."""
    if scan_poses is None or len(scan_poses) == 0 or spacing <= 0:
        return np.zeros((0, 3))
    centres = np.asarray(scan_poses, np.float64).reshape(-1, 4, 4)[:, :3, 3]
    centres = centres[np.isfinite(centres).all(axis=1)]
    kept: np.ndarray = centres[voxel_downsample(centres, spacing, most, np.random.default_rng(seed))]
    return kept


def build_view_index(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None, up: np.ndarray,
                     config: ViewIndexConfig | None = None, renderer: MeshRenderer | None = None,
                     progress: Callable[[float], None] | None = None,
                     scan_poses: np.ndarray | None = None) -> ViewIndex:
    """Render the view index of a mesh (world frame, metres; up (3,) against gravity);
    progress: as render_views'; scan_poses: (S, 4, 4) cameras of a scan of the scene, whose
    centres join the eyes (`ViewIndexConfig.scan_eye_spacing`)."""
    cfg = config or ViewIndexConfig()
    renderer = renderer or MeshRenderer(vertices, faces, colors)
    poses = virtual_poses(vertices, up, renderer, cfg.positions, cfg.yaws, cfg.pitches_deg, cfg.height_range,
                          min_clearance=cfg.min_clearance, seed=cfg.seed,
                          extra_eyes=scan_eyes(scan_poses, cfg.scan_eye_spacing, cfg.positions, cfg.seed),
                          per_m2=cfg.positions_per_m2, max_positions=cfg.max_positions)
    if len(poses) == 0:
        return ViewIndex.empty()
    depth, color = render_views(renderer, poses, cfg.batch_views, progress)
    valid = depth > 0
    keep = valid.mean(axis=1) >= cfg.min_valid
    depth, color, valid, poses = depth[keep], color[keep], valid[keep], poses[keep]
    norm = normalised_color(color, valid)
    norm *= COLOR_SCALE
    np.rint(norm, out=norm)
    np.clip(norm, -127, 127, out=norm)
    return ViewIndex(poses.astype(np.float32), depth.astype(np.float16), norm.astype(np.int8))


@dataclass
class QueryThumbnail:
    """depth (P,) metres (0 = no surface), color (P, 3) normalised x COLOR_SCALE, known (P,)
    bool: inside the query's field of view. P = THUMB_HEIGHT * THUMB_WIDTH."""

    depth: np.ndarray
    color: np.ndarray | None
    known: np.ndarray


def query_thumbnail(depth: np.ndarray, color: np.ndarray | None, intr: Intrinsics,
                    rotation: np.ndarray | None = None) -> QueryThumbnail:
    """Resample a (H, W) metric depth (0 = invalid) and (H, W, 3) uint8 colour of camera
    `intr` into the canonical view camera, box-filtered: about 4 x 4 query samples per pixel.
    rotation: (3, 3) canonical-from-query camera rotation about the shared centre, or None for
    the same axes; the query then appears as a camera turned by it would see the scene (its
    z-depths those of the turned camera), and the canonical pixels it does not reach are not
    `known`."""
    view = VIEW_INTRINSICS
    step = max(1, int(min(intr.fx, intr.fy) / view.fx / 4))
    d = np.asarray(depth, np.float32)[::step, ::step]
    h, w = d.shape
    xq = (np.arange(w, dtype=np.float32) * step + 0.5 * step - intr.cx) / intr.fx
    yq = (np.arange(h, dtype=np.float32) * step + 0.5 * step - intr.cy) / intr.fy
    p = view.width * view.height
    if rotation is None:
        # the same axes: columns and rows map separately
        x, y = xq * view.fx + view.cx, yq * view.fy + view.cy
        col, row = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        cin, rin = (col >= 0) & (col < view.width), (row >= 0) & (row < view.height)
        cell = (row[rin][:, None] * view.width + col[cin][None, :]).reshape(-1)
        dsub = d[np.ix_(rin, cin)].reshape(-1)

        def pixels(a: np.ndarray) -> np.ndarray:
            out: np.ndarray = a[np.ix_(rin, cin)].reshape(-1, *a.shape[2:])
            return out
    else:
        r = np.asarray(rotation, np.float32)
        rays = np.empty((h, w, 3), np.float32)
        rays[..., 0], rays[..., 1], rays[..., 2] = xq[None, :], yq[:, None], 1.0
        turned = rays.reshape(-1, 3) @ r.T
        z = turned[:, 2]
        ahead = z > 1e-3
        safe = np.where(ahead, z, 1.0)
        col = np.floor(turned[:, 0] / safe * view.fx + view.cx).astype(np.int64)
        row = np.floor(turned[:, 1] / safe * view.fy + view.cy).astype(np.int64)
        inside = ahead & (col >= 0) & (col < view.width) & (row >= 0) & (row < view.height)
        cell = (row * view.width + col)[inside]
        # the turned camera's z-depth of the query's point: its ray's z times the query's z-depth
        dsub = (d.reshape(-1) * z)[inside]

        def pixels(a: np.ndarray) -> np.ndarray:
            out: np.ndarray = a.reshape(h * w, *a.shape[2:])[inside]
            return out
    valid = np.isfinite(dsub) & (dsub > 0)
    total = np.bincount(cell, minlength=p).astype(np.float32)
    nvalid = np.bincount(cell, weights=valid, minlength=p)
    dsum = np.bincount(cell, weights=np.where(valid, dsub, 0.0), minlength=p)
    expected = (intr.fx / view.fx / step) * (intr.fy / view.fy / step)
    known = total >= 0.5 * expected
    has = known & (nvalid >= 0.5 * np.maximum(total, 1))
    qd = np.where(has, dsum / np.maximum(nvalid, 1), 0.0).astype(np.float32)
    qc = None
    if color is not None:
        c = pixels(np.asarray(color)[::step, ::step]).reshape(-1, 3).astype(np.float64)
        csum = np.stack([np.bincount(cell, weights=c[:, k] * valid, minlength=p) for k in range(3)], axis=1)
        mean = (csum / np.maximum(nvalid, 1)[:, None]).astype(np.float32)
        qc = (normalised_color(mean, has) * COLOR_SCALE).astype(np.float32)
    return QueryThumbnail(qd, qc, known)


def keyframe_index(frames: list[tuple[np.ndarray | None, np.ndarray, Intrinsics, np.ndarray]]) -> ViewIndex:
    """Real RGB-D frames with known poses (colour (H, W, 3) uint8 or None, depth (H, W) metres,
    intrinsics, world_from_camera (4, 4)) as views: their thumbnails in the canonical camera.
    Pixels outside a keyframe's field of view read as 'no surface'; a query from the same
    camera leaves the same pixels out, so this costs nothing there."""
    if not frames:
        return ViewIndex.empty()
    thumbs = [query_thumbnail(d, c, i) for c, d, i, _ in frames]
    p = THUMB_WIDTH * THUMB_HEIGHT
    color = np.stack([t.color if t.color is not None else np.zeros((p, 3), np.float32) for t in thumbs])
    return ViewIndex(np.stack([np.asarray(pose, np.float32) for *_, pose in frames]),
                     np.stack([t.depth for t in thumbs]).astype(np.float16),
                     np.clip(np.rint(color), -127, 127).astype(np.int8))


def concatenate(*indices: ViewIndex) -> ViewIndex:
    """One index holding the views of all."""
    return ViewIndex(np.concatenate([i.world_from_camera for i in indices]), np.concatenate([i.depth for i in indices]),
                     np.concatenate([i.color for i in indices]))
