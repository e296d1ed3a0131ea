"""Routing of 'gatsloc': the scene's table rows down the grid of a frame's cells, into 3D-3D
correspondences.

Every comparison reads a row's embedding of the cell's distance bin (the cell's depth picks it).
1. Gate (level 1/16, brute force over groups): near rows are grouped (a voxel of
   `gate_spacing`, at most `group_rows` rows a group) and each group's coarse embedding is its
   rows' mean; every group is compared with every coarse cell with depth, and the groups whose
   best coarse cell matches them best go on, best first, until they hold `gate_rows` rows. A
   row no coarse cell ranks high goes no further ('none' skips the gate: each fine cell
   against every row, for diagnosis).
2. Coarse level (1/16): each coarse cell keeps the rows of its `coarse_groups` best groups of
   those (a group is about a coarse cell's footprint at a few metres).
3. Fine level (1/8): each fine cell compares its own embedding with the rows its parent cell
   kept and takes the best; a ratio test against the best row more than `ratio_distance`
   away (neighbouring rows look alike and must not veto each other).
4. One-to-one: a row claimed by several fine cells keeps the one that scores highest (mutual
   nearest neighbours within the candidates).
5. Each surviving cell's camera point is its centre pixel back-projected with its depth (or the
   depth nearest the median of the cell's valid pixels, where the centre has none); its world
   point the row's point.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.geometry import backproject_pixels
from methods.gatsloc.encoder import COARSE_STRIDE, FINE_STRIDE, GridInput, cell_centres
from methods.gatsloc.table import VertexTable, depth_bin, voxel_rows


@dataclass
class MatchConfig:
    """gate: 'cell' (groups of at most `group_rows` rows, `gate_spacing` metres across, that match
    some coarse cell best go on until they hold `gate_rows` rows, and each coarse cell keeps the
    rows of its `coarse_groups` best of those) or 'none' (no gate); ratio: best minus second-best
    similarity (cosine) a match must clear; ratio_distance: metres apart a second-best row must
    be to count; min_similarity: cosine below which no fine match is taken; max_matches: the
    best matches by similarity passed on."""

    gate: str = "cell"
    gate_spacing: float = 0.18
    group_rows: int = 8
    gate_rows: int = 5000
    coarse_groups: int = 12
    ratio: float = 0.02
    ratio_distance: float = 0.25
    min_similarity: float = 0.3
    max_matches: int = 800


@dataclass
class Matches:
    """camera: (N, 3) float64 camera-frame points; world: (N, 3) float64; score: (N,) cosine;
    cell: (N,) fine cell; row: (N,) table row; gate_row, gate_cell: (G,) the (row, coarse cell)
    pairs that passed the gate (what a diagnosis of the routing reads)."""

    camera: np.ndarray
    world: np.ndarray
    score: np.ndarray
    cell: np.ndarray
    row: np.ndarray
    gate_row: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    gate_cell: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.camera)


@dataclass
class TableMatrices:
    """A table as the routing multiplies it: fine and coarse (B, M, D) float32 unit rows per
    distance bin; the gate's groups of rows (near rows, at most `group_rows` of them): (B, G, D)
    unit means of their rows' coarse embeddings, members (G, group_rows) rows (-1 past a
    group's size) and group_size (G,)."""

    fine: np.ndarray
    coarse: np.ndarray
    groups: np.ndarray
    members: np.ndarray
    group_size: np.ndarray
    depth_bins: np.ndarray

    @classmethod
    def of(cls, table: VertexTable, gate_spacing: float = MatchConfig.gate_spacing,
           group_rows: int = MatchConfig.group_rows) -> TableMatrices:
        f = np.ascontiguousarray(_unit(table.fine).transpose(1, 0, 2))
        c = np.ascontiguousarray(_unit(table.coarse).transpose(1, 0, 2))
        group_of, members = _groups(table.points, gate_spacing, group_rows)
        n = len(members)
        sums = np.zeros((c.shape[0], n, c.shape[2]), np.float32)
        for b in range(c.shape[0]):
            np.add.at(sums[b], group_of, c[b])
        groups = sums / np.maximum(np.linalg.norm(sums, axis=-1, keepdims=True), 1e-6)
        return cls(f, c, np.ascontiguousarray(groups), members, np.bincount(group_of, minlength=n), table.depth_bins)


def _groups(points: np.ndarray, spacing: float, cap: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows grouped by voxels of `spacing`, a voxel of more than `cap` rows split into groups
    of `cap`: (M,) group of each row and (G, cap) the rows of each group, -1 padded."""
    if len(points) == 0:
        return np.zeros(0, np.int64), np.zeros((0, cap), np.int64)
    voxel, _ = voxel_rows(points.astype(np.float64), np.ones(len(points), bool), spacing)
    order = np.argsort(voxel, kind="stable")
    v = voxel[order]
    starts = np.flatnonzero(np.r_[True, v[1:] != v[:-1]])
    rank = np.arange(len(v)) - np.repeat(starts, np.diff(np.r_[starts, len(v)]))
    _, group = np.unique(v * (len(v) // cap + 1) + rank // cap, return_inverse=True)
    members = np.full((int(group.max()) + 1, cap), -1, np.int64)
    members[group, rank % cap] = order
    group_of = np.empty(len(v), np.int64)
    group_of[order] = group
    return group_of, members


def _unit(q: np.ndarray) -> np.ndarray:
    f = q.astype(np.float32)
    out: np.ndarray = f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-6)
    return out


def _scores(q: np.ndarray, bins: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(n, M) similarities of query rows q (n, D), each against its own bin's rows (B, M, D).
    The queries of one bin are multiplied together straight into their block of the output
    (sorted by bin, then put back in order)."""
    order = np.argsort(bins, kind="stable")
    sorted_bins = bins[order]
    out = np.empty((len(q), rows.shape[1]), np.float32)
    qs = q[order]
    for b in np.unique(sorted_bins):
        lo, hi = np.searchsorted(sorted_bins, [b, b + 1])
        np.matmul(qs[lo:hi], rows[b].T, out=out[lo:hi])
    if np.all(order[1:] > order[:-1]):
        return out
    back = np.empty_like(out)
    back[order] = out
    return back


def cell_depths(gi: GridInput, stride: int) -> np.ndarray:
    """(cells,) depth of each cell's centre pixel, or the depth nearest the median of its valid
    pixels when the centre has none; 0 = no depth in the cell."""
    hp, w = gi.x.shape[2], gi.x.shape[3]
    rows, cols = hp // stride, w // stride
    d = np.zeros((hp, w), np.float32)
    d[: gi.depth.shape[0]] = gi.depth
    blocks = d.reshape(rows, stride, cols, stride).transpose(0, 2, 1, 3).reshape(rows * cols, -1)
    centre = blocks[:, (stride // 2) * stride + stride // 2]
    valid = blocks > 0
    count = valid.sum(axis=1)
    out = np.where(centre > 0, centre, 0.0).astype(np.float32)
    # a cell whose centre has no depth but enough valid pixels: the one nearest their median
    need = np.flatnonzero((centre <= 0) & (count >= stride))
    if len(need):
        b, v = blocks[need], valid[need]
        med = np.nanmedian(np.where(v, b, np.nan), axis=1)
        pick = np.argmin(np.abs(np.where(v, b, np.inf) - med[:, None]), axis=1)
        out[need] = b[np.arange(len(need)), pick]
    return out


def _median_of_four(z: np.ndarray) -> np.ndarray:
    """(n,) median of each row of z (n, 4) over its finite values (NaN sorts last); NaN for
    a row of none."""
    s = np.sort(z, axis=1)
    c = np.isfinite(z).sum(axis=1)
    lo = s[np.arange(len(z)), np.maximum((c - 1) // 2, 0)]
    hi = s[np.arange(len(z)), np.maximum(c // 2, 0)]
    out: np.ndarray = np.where(c > 0, (lo + hi) / 2, np.nan)
    return out


def route(gi: GridInput, fine_q: np.ndarray, coarse_q: np.ndarray, table: VertexTable, mats: TableMatrices,
          cfg: MatchConfig) -> Matches:
    """Correspondences of one encoded frame (fine_q, coarse_q: (cells, D) unit rows) with the
    scene's table."""
    hp, w = gi.x.shape[2], gi.x.shape[3]
    hf, wf = hp // FINE_STRIDE, w // FINE_STRIDE
    hc, wc = hp // COARSE_STRIDE, w // COARSE_STRIDE
    z_fine = cell_depths(gi, FINE_STRIDE)
    bin_fine = depth_bin(z_fine, mats.depth_bins)
    parent = ((np.arange(hf)[:, None] // 2) * wc + np.arange(wf)[None, :] // 2).ravel()
    fcells = np.flatnonzero(z_fine > 0)
    empty = Matches(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64))
    m = len(table)
    if len(fcells) == 0 or m == 0:
        return empty
    if cfg.gate == "none":
        sf = _scores(fine_q[fcells], bin_fine[fcells], mats.fine)
        k = min(8, m)
        top = np.argpartition(-sf, k - 1, axis=1)[:, :k]
        sims = np.take_along_axis(sf, top, axis=1)
        return _finish(gi, fcells, top, sims, table, z_fine, cfg, top.ravel(), np.repeat(parent[fcells], k))
    # a coarse cell's distance: the median of its fine cells' depths
    z_coarse = np.zeros(hc * wc)
    zf = np.where(z_fine > 0, z_fine, np.nan).reshape(hc, 2, wc, 2).transpose(0, 2, 1, 3).reshape(hc * wc, 4)
    ccells = np.flatnonzero(np.isfinite(zf).any(axis=1))
    z_coarse[ccells] = _median_of_four(zf[ccells])
    bin_coarse = depth_bin(z_coarse[ccells], mats.depth_bins)
    slot_of_coarse = np.full(hc * wc, -1, np.int64)
    slot_of_coarse[ccells] = np.arange(len(ccells))
    slot = slot_of_coarse[parent[fcells]]
    # the gate: the groups that match some coarse cell best; each coarse cell keeps its
    # `coarse_groups` best of those, and the fine cells below it choose among their rows
    sg, kept = _gate(coarse_q[ccells], bin_coarse, mats, cfg.gate_rows)
    kg = min(cfg.coarse_groups, len(kept))
    sk = sg[:, kept]
    top = np.argpartition(sk, len(kept) - kg, axis=1)[:, len(kept) - kg:] if kg < len(kept) else \
        np.tile(np.arange(len(kept)), (len(ccells), 1))
    rows = mats.members[kept[top]].reshape(len(ccells), -1)             # (C, kg * group_rows), -1 padded
    sims = _fine_scores(fine_q[fcells], bin_fine[fcells], slot, _child_index(fcells, wf), rows, bin_coarse, mats)
    cand = rows[slot]
    sims[cand < 0] = -1.0
    real = rows >= 0
    return _finish(gi, fcells, cand, sims, table, z_fine, cfg, rows[real],
                   np.repeat(ccells, rows.shape[1])[real.ravel()])


def _child_index(fcells: np.ndarray, wf: int) -> np.ndarray:
    """(F,) which of its coarse parent's four children (0..3, row-major) each fine cell is."""
    out: np.ndarray = (fcells // wf % 2) * 2 + fcells % wf % 2
    return out


def _fine_scores(q: np.ndarray, bins: np.ndarray, slot: np.ndarray, child: np.ndarray, rows: np.ndarray,
                 parent_bins: np.ndarray, mats: TableMatrices) -> np.ndarray:
    """(F, k) similarities of fine cells q (F, D) with their parent's candidate rows (C, k):
    per parent, its candidates' embeddings in its own distance bin against its (up to four)
    children at once; a child in another bin than its parent is scored against its own."""
    emb = mats.fine[parent_bins[:, None], rows]                          # (C, k, D)
    children = np.zeros((len(rows), 4, q.shape[1]), np.float32)
    children[slot, child] = q
    sims: np.ndarray = np.matmul(emb, children.transpose(0, 2, 1))[slot, :, child]
    other = np.flatnonzero(bins != parent_bins[slot])
    if len(other):
        own = mats.fine[bins[other][:, None], rows[slot[other]]]        # (n, k, D)
        sims[other] = np.einsum("nkd,nd->nk", own, q[other])
    return sims


def _gate(q: np.ndarray, bins: np.ndarray, mats: TableMatrices, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """(C, G) similarities of the coarse cells q (C, D) with the groups, and the groups whose
    best coarse cell matches them best, best first, until they hold `rows` rows."""
    sg = _scores(q, bins, mats.groups)
    order = np.argsort(-sg.max(axis=0))
    n = int(np.searchsorted(np.cumsum(mats.group_size[order]), rows)) + 1
    return sg, order[:n]


def _finish(gi: GridInput, fcells: np.ndarray, cand: np.ndarray, sims: np.ndarray, table: VertexTable,
            z_fine: np.ndarray, cfg: MatchConfig, gate_row: np.ndarray, gate_cell: np.ndarray) -> Matches:
    """Cell-side choice among each fine cell's candidate rows (F, k) with similarities (F, k):
    the best, a ratio test against the best far enough from it, one cell per row."""
    hp, w = gi.x.shape[2], gi.x.shape[3]
    hf, wf = hp // FINE_STRIDE, w // FINE_STRIDE
    best = np.argmax(sims, axis=1)
    f_idx = np.arange(len(fcells))
    s1 = sims[f_idx, best]
    r1 = cand[f_idx, best]
    # the ratio test fails where a row far enough from the best scores within `ratio` of it:
    # only the few rows that close in score need their distance
    f, j = np.nonzero(sims > (s1 - cfg.ratio)[:, None])
    diff = table.points[cand[f, j]] - table.points[r1[f]]
    vetoed = np.zeros(len(fcells), bool)
    vetoed[f[np.einsum("nd,nd->n", diff, diff) > cfg.ratio_distance ** 2]] = True
    keep = (s1 >= cfg.min_similarity) & ~vetoed
    fcells, r1, s1 = fcells[keep], r1[keep], s1[keep]
    # one cell per row: the best-scoring claim wins
    order = np.lexsort((-s1, r1))
    first = np.ones(len(order), bool)
    first[1:] = r1[order][1:] != r1[order][:-1]
    sel = order[first]
    sel = sel[np.argsort(-s1[sel])][: cfg.max_matches]
    fcells, r1, s1 = fcells[sel], r1[sel], s1[sel]
    uv = cell_centres(hf, wf, FINE_STRIDE)[fcells]
    camera = backproject_pixels(uv, z_fine[fcells].astype(np.float64), gi.intrinsics)
    return Matches(camera, table.points[r1].astype(np.float64), s1.astype(np.float64), fcells, r1, gate_row,
                   gate_cell)
