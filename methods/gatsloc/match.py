"""Routing of 'gatsloc': the scene's table rows down the grid of a frame's cells, into 3D-3D
correspondences.

Every comparison reads a row's embedding of the cell's distance bin (the cell's depth picks it).
1. Coarse level (1/16), brute force: every table row against every coarse cell with depth;
   the `gate_rows` rows whose best coarse cell matches them best go on, and each coarse cell
   keeps its `coarse_k` best of those. This is the gate: a row no coarse cell ranks high goes
   no further ('none' skips it: each fine cell against every row, for diagnosis).
2. Fine level (1/8): each fine cell compares its own embedding with the rows its parent cell
   kept and takes the best; a ratio test against the best row more than `ratio_distance`
   away (neighbouring rows look alike and must not veto each other).
3. One-to-one: a row claimed by several fine cells keeps the one that scores highest (mutual
   nearest neighbours within the candidates).
4. Each surviving cell's camera point is its centre pixel back-projected with its depth (or the
   depth nearest the median of the cell's valid pixels, where the centre has none); its world
   point the row's point.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.geometry import backproject_pixels
from methods.gatsloc.encoder import COARSE_STRIDE, FINE_STRIDE, GridInput, cell_centres
from methods.gatsloc.table import VertexTable, depth_bin


@dataclass
class MatchConfig:
    """gate: 'cell' (the `gate_rows` rows that match some coarse cell best go on, and each
    coarse cell keeps its `coarse_k` best of them) or 'none' (no gate);
    ratio: best minus second-best similarity (cosine) a match must clear; ratio_distance:
    metres apart a second-best row must be to count; min_similarity: cosine below which no
    fine match is taken; max_matches: the best matches by similarity passed on."""

    gate: str = "cell"
    gate_rows: int = 5000
    coarse_k: int = 96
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
    """A table as the routing multiplies it: per distance bin (D, M) float32 unit columns of
    the fine and coarse embeddings."""

    fine_columns: np.ndarray
    coarse_columns: np.ndarray
    depth_bins: np.ndarray

    @classmethod
    def of(cls, table: VertexTable) -> TableMatrices:
        f, c = _unit(table.fine), _unit(table.coarse)
        return cls(np.ascontiguousarray(f.transpose(1, 2, 0)), np.ascontiguousarray(c.transpose(1, 2, 0)),
                   table.depth_bins)


def _unit(q: np.ndarray) -> np.ndarray:
    f = q.astype(np.float32)
    out: np.ndarray = f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-6)
    return out


def _scores(q: np.ndarray, bins: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """(n, M) similarities of query rows q (n, D), each against its own bin's columns."""
    out = np.empty((len(q), columns.shape[2]), np.float32)
    for b in np.unique(bins):
        sel = bins == b
        out[sel] = q[sel] @ columns[b]
    return out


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
    med = np.zeros(len(blocks), np.float32)
    some = count > 0
    med[some] = np.nanmedian(np.where(valid[some], blocks[some], np.nan), axis=1)
    pick = np.argmin(np.abs(np.where(valid, blocks, np.inf) - med[:, None]), axis=1)
    nearest = blocks[np.arange(len(blocks)), pick]
    out = np.where(centre > 0, centre, np.where(count >= stride, nearest, 0.0))
    return out.astype(np.float32)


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
        sf = _scores(fine_q[fcells], bin_fine[fcells], mats.fine_columns)
        k = min(8, m)
        top = np.argpartition(-sf, k - 1, axis=1)[:, :k]
        sims = np.take_along_axis(sf, top, axis=1)
        return _finish(gi, fcells, top, sims, table, z_fine, cfg, top.ravel(), np.repeat(parent[fcells], k))
    # a coarse cell's distance: the median of its fine cells' depths
    z_coarse = np.zeros(hc * wc)
    zf = np.where(z_fine > 0, z_fine, np.nan).reshape(hc, 2, wc, 2).transpose(0, 2, 1, 3).reshape(hc * wc, 4)
    ccells = np.flatnonzero(np.isfinite(zf).any(axis=1))
    z_coarse[ccells] = np.nanmedian(zf[ccells], axis=1)
    sc = _scores(coarse_q[ccells], depth_bin(z_coarse[ccells], mats.depth_bins), mats.coarse_columns)   # (C, M)
    # rows whose best coarse cell matches them well enough go on; each coarse cell keeps its
    # best `coarse_k` of those, and the fine cells below it choose among them
    best = sc.max(axis=0)
    keep = np.argpartition(-best, cfg.gate_rows - 1)[: cfg.gate_rows] if m > cfg.gate_rows else np.arange(m)
    sk = sc[:, keep]
    k = min(cfg.coarse_k, len(keep))
    top = np.argpartition(-sk, k - 1, axis=1)[:, :k] if k < len(keep) else np.tile(np.arange(len(keep)),
                                                                                      (len(ccells), 1))
    slot_of_coarse = np.full(hc * wc, -1, np.int64)
    slot_of_coarse[ccells] = np.arange(len(ccells))
    local = top[slot_of_coarse[parent[fcells]]]                          # (F, k) indices into keep
    sf = _scores(fine_q[fcells], bin_fine[fcells], mats.fine_columns[:, :, keep])
    sims = np.take_along_axis(sf, local, axis=1)
    cand = keep[local]
    return _finish(gi, fcells, cand, sims, table, z_fine, cfg, keep[top].ravel(), np.repeat(ccells, k))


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
    # second best among rows far enough from the best
    far = np.linalg.norm(table.points[cand] - table.points[r1][:, None], axis=2) > cfg.ratio_distance
    s2 = np.max(np.where(far, sims, -1.0), axis=1)
    keep = (s1 >= cfg.min_similarity) & (s1 - s2 >= cfg.ratio)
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
