"""Hierarchical vertex-to-cell routing at inference (the paper's Sec. 3.3-3.4), in numpy.

Per frame: level 0 keeps the vertices the in-image classifier accepts; at each level 1..6 a
vertex's candidate cells are the children of its candidates at the level above, of which the
`candidates[l]` nearest (Euclidean, in that level's embedding) are kept, then those whose
confidence head says no are dropped; the offset head places each final hypothesis inside its
32x64 cell. Every step is over arrays of (vertex, cell) hypotheses; nothing loops over vertices.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from core.geometry import children_table, parent_cell, pixel_of_cell
from methods.paper.encoders import ImageEmbedding, ModelBundle, as_float32


@dataclass
class RoutingConfig:
    """candidates[l - 1]: cells kept per vertex at level l (1..6); the paper keeps 1 at the
    halves, then 3, 3, 3, and 4 at the finest grid (it lists 1, 3, 3, 3, 4 for five levels; we
    keep 3 at both levels 2 and 3). Thresholds apply to the head probabilities."""

    candidates: tuple[int, ...] = (1, 3, 3, 3, 3, 4)
    in_image_threshold: float = 0.5
    confidence_threshold: tuple[float, ...] = (0.5, 0.5, 0.5, 0.5, 0.5, 0.5)
    max_in_image: int = 6000    # most vertices kept at level 0, by probability
    min_in_image: int = 2000    # keep at least this many at level 0 even below the threshold
    min_keep_fraction: float = 0.25  # a level keeps at least this share of its hypotheses (best first)
    start_level: int = 1        # > 1: brute-force top-k over all cells of that level first
    max_hypotheses: int = 60000  # final (vertex, cell) pairs, best confidence first
    keep_trace: bool = False     # record the hypotheses of every level (figures, rates)
    chunk: int = 4096  # vertices per level-0 call: small enough to stay in cache (the result does not depend on it)


@dataclass
class Routed:
    """Output of `route`: one row per surviving (vertex, final cell) hypothesis.

    vertex_index (K,) int64 into the scene's vertices; cell (K,) int64 at the finest level;
    uv (K, 2) float32 net-image pixels (u along width); confidence (K,) float32 in [0, 1]
    (product of the head probabilities along the path); level_counts: distinct vertices
    surviving each level 0..6. trace[l] = (vertex (M,), cell (M,)) per level when asked for.
    """

    vertex_index: np.ndarray
    cell: np.ndarray
    uv: np.ndarray
    confidence: np.ndarray
    level_counts: list[int]
    trace: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.vertex_index)


def split_levels(vertex_embeddings: np.ndarray, level_dims: Sequence[int]) -> list[np.ndarray]:
    """(N, sum(level_dims)) -> one C-contiguous (N, dim_l) array per level. Routing reads one
    level at a time: a column slice of the whole matrix is strided, and feeding it to the
    level-0 classifier would copy it on every request, so a worker splits once per scene
    (`PaperState.levels`)."""
    out, start = [], 0
    for d in level_dims:
        out.append(np.ascontiguousarray(vertex_embeddings[:, start:start + d]))
        start += d
    return out


def _levels(bundle: ModelBundle, vertex_embeddings: np.ndarray | Sequence[np.ndarray]) -> list[np.ndarray]:
    """Per-level arrays (views into the matrix, or the given split) after checking the shapes."""
    dims = list(bundle.level_dims)
    if isinstance(vertex_embeddings, np.ndarray):
        if vertex_embeddings.ndim != 2 or vertex_embeddings.shape[1] != sum(dims):
            raise ValueError(f"vertex embeddings must be (N, {sum(dims)}), got {vertex_embeddings.shape}")
        return [vertex_embeddings[:, sl] for sl in bundle.level_slices]
    levels = list(vertex_embeddings)
    if [e.shape[1] if e.ndim == 2 else -1 for e in levels] != dims or len({len(e) for e in levels}) != 1:
        raise ValueError(f"vertex embedding levels must be (N, d) for d in {dims}, got {[e.shape for e in levels]}")
    return levels


def in_image_probability(bundle: ModelBundle, e0: np.ndarray, image: ImageEmbedding,
                         chunk: int = 4096) -> np.ndarray:
    """(N,) float32 level-0 probability that each vertex is seen in the frame; e0: (N, dim_0)
    level-0 vertex embeddings (contiguous rows are read without a copy)."""
    f0 = image.levels[0][0]
    out = np.empty(len(e0), np.float32)
    for s in range(0, len(e0), chunk):
        out[s:s + chunk] = bundle.in_image_probability(e0[s:s + chunk], f0)
    return out


def level0_keep(p0: np.ndarray, cfg: RoutingConfig, gate: np.ndarray | None = None) -> np.ndarray:
    """Sorted int64 ids of the vertices level 0 lets through, from their (N,) in-image
    probabilities: those above the threshold, at least cfg.min_in_image (best first), at most
    cfg.max_in_image (best first); with `gate` (ids a gate let through) only the cap applies."""
    if gate is None:
        keep = np.flatnonzero(p0 > cfg.in_image_threshold)
        if len(keep) < cfg.min_in_image:
            keep = np.argsort(-p0)[: cfg.min_in_image]
    else:
        keep = gate
    if len(keep) > cfg.max_in_image:
        keep = keep[np.argsort(-p0[keep])[: cfg.max_in_image]]
    return np.sort(keep).astype(np.int64)


def _top_k_per_row(dist: np.ndarray, k: int) -> np.ndarray:
    """(R, C) -> (R, min(k, C)) column indices of the k smallest values per row, ascending."""
    k = min(k, dist.shape[1])
    if k < dist.shape[1]:
        idx = np.argpartition(dist, k - 1, axis=1)[:, :k]
    else:
        idx = np.broadcast_to(np.arange(dist.shape[1]), dist.shape).copy()
    order = np.argsort(np.take_along_axis(dist, idx, axis=1), axis=1)
    return np.take_along_axis(idx, order, axis=1)


def _descend(e: np.ndarray, f: np.ndarray, hv: np.ndarray, hc: np.ndarray,
             level: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Children of the hypotheses (hv, hc) at level-1, the k nearest per vertex at `level`.

    hv must be sorted (hypotheses of a vertex contiguous). Returns new (vertex, cell) arrays,
    again grouped by vertex, then `ev`, the float32 embeddings of the distinct vertices, and
    each new hypothesis' row in it (the confidence head reads them without a second gather).
    """
    kids = children_table(level - 1)[hc]                     # (M, c)
    c = kids.shape[1]
    verts, start, per = np.unique(hv, return_index=True, return_counts=True)
    group = np.repeat(np.arange(len(verts)), per)
    ev = as_float32(e[verts])                                # (V, d)
    diff = f[kids] - ev[group][:, None, :]                   # (M, c, d)
    dist = np.einsum("mcd,mcd->mc", diff, diff)
    pos = np.arange(len(hv)) - np.repeat(start, per)
    width = int(per.max())
    dense = np.full((len(verts), width, c), np.inf, np.float32)
    dense[group, pos] = dist
    cells = np.full((len(verts), width, c), -1, np.int64)
    cells[group, pos] = kids
    dense, cells = dense.reshape(len(verts), -1), cells.reshape(len(verts), -1)
    pick = _top_k_per_row(dense, k)
    new_cell = np.take_along_axis(cells, pick, axis=1)
    ok = np.isfinite(np.take_along_axis(dense, pick, axis=1))
    rows = np.broadcast_to(np.arange(len(verts))[:, None], pick.shape)[ok]
    return verts[rows], new_cell[ok], ev, rows


def _brute_force(e: np.ndarray, f: np.ndarray, hv: np.ndarray, k: int, chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest cells of all cells `f` (C, d) for each vertex hv, grouped by vertex."""
    out_v, out_c = [], []
    ff = (f * f).sum(1)
    for s in range(0, len(hv), chunk):
        v = hv[s:s + chunk]
        ev = as_float32(e[v])
        dist = (ev * ev).sum(1)[:, None] - 2.0 * ev @ f.T + ff[None]
        pick = _top_k_per_row(dist, k)
        out_v.append(np.repeat(v, pick.shape[1]))
        out_c.append(pick.reshape(-1).astype(np.int64))
    return np.concatenate(out_v), np.concatenate(out_c)


def route(bundle: ModelBundle, vertex_embeddings: np.ndarray | Sequence[np.ndarray], image_embedding: ImageEmbedding,
          config: RoutingConfig | None = None, candidates: np.ndarray | None = None) -> Routed:
    """Route the scene's vertices into the frame's final grid cells.

    vertex_embeddings: (N, 768) float16/32 from ModelBundle.embed_mesh (or adapted by
    methods.paper.adapt), or that matrix already cut by `split_levels` (faster);
    image_embedding from ModelBundle.encode_image; candidates: optional vertex ids a level-0
    gate let through (e.g. methods.paper.adapt.gate_vertices): the in-image classifier then
    only ranks within them.
    """
    cfg = config or RoutingConfig()
    levels = len(bundle.level_dims)
    per_level = _levels(bundle, vertex_embeddings)
    n_vertices = len(per_level[0])
    if len(cfg.candidates) != levels - 1 or len(cfg.confidence_threshold) != levels - 1:
        raise ValueError(f"candidates and confidence_threshold need {levels - 1} entries")
    if not 1 <= cfg.start_level < levels:
        raise ValueError(f"start_level must be in [1, {levels - 1}]")
    trace: list[tuple[np.ndarray, np.ndarray]] = []

    if candidates is None:
        p0, gate = in_image_probability(bundle, per_level[0], image_embedding, cfg.chunk), None
    else:
        # the gate already decided; the classifier is only used to rank and cap
        gate = np.unique(np.asarray(candidates, np.int64))
        p0 = np.zeros(n_vertices, np.float32)
        p0[gate] = in_image_probability(bundle, per_level[0][gate], image_embedding, cfg.chunk)
        p0[gate] = np.maximum(p0[gate], 1e-3)
    hv = level0_keep(p0, cfg, gate)
    hc = np.zeros(len(hv), np.int64)
    score = p0[hv]
    counts = [len(hv)]
    if cfg.keep_trace:
        trace.append((hv.copy(), hc.copy()))

    for level in range(1, levels):
        if level < cfg.start_level:
            counts.append(counts[-1])
            if cfg.keep_trace:
                trace.append((np.zeros(0, np.int64), np.zeros(0, np.int64)))
            continue
        e = per_level[level]
        f = image_embedding.levels[level].astype(np.float32)
        brute = level == cfg.start_level and level > 1
        if len(hv) == 0:
            nv, nc, ev = hv, hc, None
        elif brute:
            nv, nc = _brute_force(e, f, hv, cfg.candidates[level - 1], cfg.chunk)
            ev = as_float32(e[nv])
        else:
            nv, nc, ev, rows = _descend(e, f, hv, hc, level, cfg.candidates[level - 1])
            ev = ev[rows]
        conf = bundle.heads.confidence(level, f[nc], ev) if ev is not None and len(nv) else np.zeros(0, np.float32)
        if brute:
            prior = p0[nv]
        else:
            prior = _path_score(hv, hc, score, nv, parent_cell(nc, level), len(image_embedding.levels[level - 1]))
        ok = conf > cfg.confidence_threshold[level - 1]
        floor = int(np.ceil(cfg.min_keep_fraction * len(nv)))
        if ok.sum() < floor:
            # a head less sure than its threshold everywhere ranks rather than empties the frame
            ok = np.zeros(len(nv), bool)
            ok[np.argsort(-conf)[:floor]] = True
        hv, hc = nv[ok], nc[ok]
        score = prior[ok] * conf[ok]
        counts.append(int(len(np.unique(hv))))
        if cfg.keep_trace:
            trace.append((hv.copy(), hc.copy()))

    if len(hv) > cfg.max_hypotheses:
        best = np.sort(np.argsort(-score)[: cfg.max_hypotheses])
        hv, hc, score = hv[best], hc[best], score[best]
    e6 = per_level[-1]
    f6 = image_embedding.levels[-1].astype(np.float32)
    if len(hv):
        offset = bundle.heads.offset(f6[hc], as_float32(e6[hv]))
    else:
        offset = np.zeros((0, 2), np.float32)
    height, width = bundle.input_size
    uv = pixel_of_cell(hc, offset, levels - 1, width, height).astype(np.float32)
    return Routed(hv, hc, uv, score.astype(np.float32), counts, trace)


def _path_score(prev_v: np.ndarray, prev_c: np.ndarray, prev_score: np.ndarray,
                q_v: np.ndarray, q_parent: np.ndarray, prev_cells: int) -> np.ndarray:
    """Score of the parent hypothesis (q_v, q_parent) among (prev_v, prev_c), which holds it."""
    key = prev_v * prev_cells + prev_c
    order = np.argsort(key)
    pos = np.searchsorted(key[order], q_v * prev_cells + q_parent)
    score: np.ndarray = prev_score[order][np.minimum(pos, len(order) - 1)]
    return score
