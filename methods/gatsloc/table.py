"""Per-scene learning of 'gatsloc': vertex embeddings from renders of the mesh over the whole pose
envelope, read by the frozen grid encoder (the paper's stage 3, from renders).

The mesh's static vertices are grouped into voxels of `spacing`; each group is one row of the
table. Every rendered view is encoded; each fine cell's embedding goes to the row of the vertex
its centre ray hits, and so does the coarse cell that contains it, into the bin of the cell's
distance. A row's embedding per bin is the normalised mean of all it received, its point the
mean of the surface points hit. Rows hit by
fewer than `min_hits` cells are dropped: the service cannot see them from anywhere.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core.geometry import Intrinsics, backproject_pixels, look_along, transform_points
from core.render import MeshRenderer
from methods.gatsloc.encoder import COARSE_STRIDE, FINE_STRIDE, GridEncoder, GridInput, cell_centres, grid_input


@dataclass
class LearnConfig:
    """views: rendered views over the pose envelope; spacing: metres between table rows;
    eye_clearance: metres between a camera and the nearest vertex; floor/ceiling margins in
    metres; pitch (up and down) and roll at most these degrees; hfov_deg: the range of horizontal
    fields of view the views are drawn from; width x height: render size (the encoder's input
    width); min_hits: fewer cells -> the row is dropped."""

    views: int = 1200
    spacing: float = 0.06
    eye_clearance: float = 0.25
    floor_margin: float = 0.2
    ceiling_margin: float = 0.2
    max_pitch_deg: float = 60.0
    max_roll_deg: float = 30.0
    hfov_deg: tuple[float, float] = (55.0, 80.0)
    width: int = 320
    height: int = 240
    min_hits: int = 2
    depth_bins: tuple[float, ...] = (1.5, 3.0)
    seed: int = 0


# embeddings are stored as int8 (x 127): unit vectors lose nothing a cosine notices
SCALE = 127.0


@dataclass
class VertexTable:
    """fine, coarse: (M, B, D) int8 unit embeddings x SCALE per row and distance bin;
    points: (M, 3) float32 world metres; hits: (M,) int32 cells that saw each row; depth_bins: (B - 1,)
    float32 metres between the bins."""

    fine: np.ndarray
    coarse: np.ndarray
    points: np.ndarray
    hits: np.ndarray
    depth_bins: np.ndarray

    def __len__(self) -> int:
        return len(self.points)

    def arrays(self) -> dict[str, np.ndarray]:
        return {"fine": self.fine, "coarse": self.coarse, "points": self.points, "hits": self.hits,
                "depth_bins": self.depth_bins}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> VertexTable:
        return cls(a["fine"], a["coarse"], a["points"], a["hits"], a["depth_bins"])


def voxel_rows(vertices: np.ndarray, static: np.ndarray, spacing: float) -> tuple[np.ndarray, int]:
    """(N,) int64 row of each vertex (-1 for movable ones) and the number of rows."""
    rows = np.full(len(vertices), -1, np.int64)
    idx = np.flatnonzero(static)
    if len(idx) == 0:
        return rows, 0
    keys = np.floor(vertices[idx] / spacing).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    rows[idx] = inverse.reshape(-1)
    return rows, int(inverse.max()) + 1


def roll_about_view(poses: np.ndarray, roll: np.ndarray) -> np.ndarray:
    c, s = np.cos(roll), np.sin(roll)
    rz = np.zeros((len(roll), 3, 3))
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    out = poses.copy()
    out[:, :3, :3] = poses[:, :3, :3] @ rz
    return out


def envelope_poses(vertices: np.ndarray, up: np.ndarray, renderer: MeshRenderer, cfg: LearnConfig) -> np.ndarray:
    """(V, 4, 4) world_from_camera: eyes anywhere inside the room from floor to ceiling, any
    heading, pitch and roll up to the configured limits."""
    from methods.views.index import up_basis, virtual_poses

    e1, e2, u = up_basis(up)
    h = np.asarray(vertices, np.float64) @ u
    floor, ceiling = np.percentile(h, 1), np.percentile(h, 99)
    top = max(cfg.floor_margin + 0.1, ceiling - floor - cfg.ceiling_margin)
    eyes = virtual_poses(vertices, u, renderer, cfg.views, 1, (0.0,), (cfg.floor_margin, top),
                         min_clearance=cfg.eye_clearance, seed=cfg.seed)[:, :3, 3]
    rng = np.random.default_rng(cfg.seed)
    n = len(eyes)
    if n == 0:
        return np.zeros((0, 4, 4))
    yaw = rng.uniform(0, 2 * np.pi, n)
    pitch = np.radians(rng.uniform(-cfg.max_pitch_deg, cfg.max_pitch_deg, n))
    fwd = (np.cos(pitch)[:, None] * (np.cos(yaw)[:, None] * e1 + np.sin(yaw)[:, None] * e2)
           + np.sin(pitch)[:, None] * u)
    poses = look_along(eyes, fwd, u)
    return roll_about_view(poses, np.radians(rng.uniform(-cfg.max_roll_deg, cfg.max_roll_deg, n)))


def view_intrinsics(rng: np.random.Generator, cfg: LearnConfig) -> Intrinsics:
    hfov = np.radians(rng.uniform(*cfg.hfov_deg))
    f = 0.5 * cfg.width / np.tan(hfov / 2)
    return Intrinsics(f, f, cfg.width / 2 - 0.5, cfg.height / 2 - 0.5, cfg.width, cfg.height)


def depth_bin(z: np.ndarray, edges: tuple[float, ...] | np.ndarray) -> np.ndarray:
    """(N,) int64 distance bin of each depth."""
    return np.searchsorted(np.asarray(edges, np.float64), np.asarray(z, np.float64), side="right")


def learn_table(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, static: np.ndarray, up: np.ndarray,
                encoder: GridEncoder, cfg: LearnConfig, renderer: MeshRenderer | None = None,
                extra_views: list[tuple[np.ndarray | None, np.ndarray, Intrinsics, np.ndarray]] | None = None,
                progress: Callable[[float], None] | None = None) -> VertexTable:
    """The scene's vertex table from `cfg.views` renders (and any real frames with known poses,
    `extra_views` [(colour, depth, intrinsics, world_from_camera)])."""
    renderer = renderer or MeshRenderer(vertices, faces, colors)
    row_of, m = voxel_rows(np.asarray(vertices, np.float64), np.asarray(static, bool), cfg.spacing)
    dim, nb = encoder.dim, len(cfg.depth_bins) + 1
    # per row and distance bin; row m collects what no row takes
    by_slot = Sums((m + 1) * nb, (dim, dim))
    by_row = Sums(m + 1, (3,))
    poses = envelope_poses(vertices, up, renderer, cfg)
    rng = np.random.default_rng(cfg.seed + 1)
    total = len(poses) + len(extra_views or [])

    def add(gi: GridInput, pose: np.ndarray, vertex: np.ndarray) -> None:
        """One view: its input and (h, w) int64 vertex map at the input's resolution."""
        fine, coarse = encoder.encode(gi.x)
        hf, wf = gi.grid_shape
        uv = cell_centres(hf, wf, FINE_STRIDE)
        iu, iv = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
        cells = np.flatnonzero(iv < gi.depth.shape[0])
        z = gi.depth[iv[cells], iu[cells]]
        keep = z > 0
        cells, z = cells[keep], z[keep]
        vid = vertex[iv[cells], iu[cells]]
        rows = np.where(vid >= 0, row_of[np.maximum(vid, 0)], -1)
        rows = np.where(rows >= 0, rows, m)
        cam = backproject_pixels(uv[cells], z, gi.intrinsics)
        parent = (iv[cells] // COARSE_STRIDE) * (wf // 2) + iu[cells] // COARSE_STRIDE
        slot = rows * nb + depth_bin(z, cfg.depth_bins)
        by_slot.add(slot, fine[cells], coarse[np.minimum(parent, len(coarse) - 1)])
        by_row.add(rows, transform_points(pose, cam))

    done = 0
    for pose in poses:
        intr = view_intrinsics(rng, cfg)
        r = renderer.render(pose, intr, with_vertex=True)
        add(grid_input(r.color, r.depth, intr), pose, r.vertex)
        done += 1
        if progress is not None and done % 8 == 0:
            progress(done / total)
    for color, depth, intr, pose in extra_views or []:
        # a real frame: the vertex under a cell is the one its depth reaches (the mesh's own
        # render from the frame's pose tells which, where the two agree)
        gi = grid_input(color if color is not None else np.zeros((*depth.shape, 3), np.uint8), depth, intr)
        r = renderer.render(pose, gi.intrinsics, with_vertex=True)
        agree = (r.depth > 0) & (np.abs(r.depth - gi.depth) < 0.05)
        add(gi, pose, np.where(agree, r.vertex, -1))
        done += 1
    (sum_f, sum_c), count = by_slot.result()
    (sum_p,), hits = by_row.result()
    keep = np.flatnonzero(hits[:m] >= cfg.min_hits)
    f = _binned(sum_f, count, m, nb)[keep]
    c = _binned(sum_c, count, m, nb)[keep]
    points = sum_p[keep] / hits[keep, None]
    if progress is not None:
        progress(1.0)
    return VertexTable(quantised(f), quantised(c), points.astype(np.float32),
                       hits[keep].astype(np.int32), np.asarray(cfg.depth_bins, np.float32))


class Sums:
    """Sums of vectors per index, added a view at a time: samples wait in a buffer and go in
    sorted, one reduction per index (numpy's unbuffered add.at is slow on long rows)."""

    def __init__(self, size: int, dims: tuple[int, ...], flush_every: int = 65536) -> None:
        self.sums = [np.zeros((size, d), np.float64) for d in dims]
        self.count = np.zeros(size, np.int64)
        self.flush_every = flush_every
        self._idx: list[np.ndarray] = []
        self._vals: list[list[np.ndarray]] = [[] for _ in dims]
        self._pending = 0

    def add(self, idx: np.ndarray, *values: np.ndarray) -> None:
        self._idx.append(idx)
        for buf, v in zip(self._vals, values, strict=True):
            buf.append(v)
        self._pending += len(idx)
        if self._pending >= self.flush_every:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        idx = np.concatenate(self._idx)
        order = np.argsort(idx, kind="stable")
        idx = idx[order]
        starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
        uniq = idx[starts]
        self.count[uniq] += np.diff(np.r_[starts, len(idx)])
        for total, buf in zip(self.sums, self._vals, strict=True):
            total[uniq] += np.add.reduceat(np.concatenate(buf)[order].astype(np.float64), starts, axis=0)
            buf.clear()
        self._idx.clear()
        self._pending = 0

    def result(self) -> tuple[list[np.ndarray], np.ndarray]:
        self._flush()
        return self.sums, self.count


def quantised(unit: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.clip(np.rint(unit * SCALE), -127, 127).astype(np.int8)
    return out


def _binned(sums: np.ndarray, count: np.ndarray, m: int, nb: int) -> np.ndarray:
    """(m, nb, D) unit means per row and distance bin; a bin no view filled takes the row's
    overall mean."""
    s = sums.reshape(m + 1, nb, -1)[:m]
    c = count.reshape(m + 1, nb)[:m]
    s = np.where(c[:, :, None] > 0, s, s.sum(axis=1, keepdims=True))
    out: np.ndarray = s / np.maximum(np.linalg.norm(s, axis=-1, keepdims=True), 1e-9)
    return out
