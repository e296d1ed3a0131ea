"""Per-vertex inputs of the mesh encoder: normalisation into [-1, 1], the 12 features, the
padded neighbour lists over mesh edges, and vertex normals.

Shared by registration (runtime) and training, so both feed the mesh encoder the same thing.
"""
from __future__ import annotations

import numpy as np

NUM_FEATURES = 12  # position (3), normal (3), colour (3), semantic colour (3)
DEFAULT_NEIGHBOURS = 8


def normalisation(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and scale that map the mesh's bounding box into [-1, 1] (same scale on all axes).

    vertices: (N, 3) float, world frame. Returns center (3,) float64 and scale (float, metres
    per unit) so that (vertices - center) / scale lies in [-1, 1].
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices must be (N, 3) with N > 0, got {v.shape}")
    lo, hi = v.min(axis=0), v.max(axis=0)
    center = (lo + hi) / 2.0
    scale = float(np.max(hi - lo) / 2.0)
    return center, max(scale, 1e-6)


def vertex_features(vertices: np.ndarray, normals: np.ndarray, colors: np.ndarray,
                    semantic_colors: np.ndarray | None, center: np.ndarray, scale: float) -> np.ndarray:
    """(N, 12) float32 mesh-encoder inputs.

    vertices: (N, 3) metres, world frame; normals: (N, 3) unit, world frame;
    colors, semantic_colors: (N, 3) uint8 (semantic None -> zeros, i.e. unknown class).
    Positions become (v - center) / scale, colours [0, 1].
    """
    n = len(vertices)
    for name, arr in (("normals", normals), ("colors", colors)):
        if arr.shape != (n, 3):
            raise ValueError(f"{name} must be ({n}, 3), got {arr.shape}")
    sem = np.zeros((n, 3), np.uint8) if semantic_colors is None else semantic_colors
    if sem.shape != (n, 3):
        raise ValueError(f"semantic_colors must be ({n}, 3), got {sem.shape}")
    out = np.empty((n, NUM_FEATURES), dtype=np.float32)
    out[:, 0:3] = (np.asarray(vertices, np.float64) - center) / scale
    out[:, 3:6] = normals
    out[:, 6:9] = np.asarray(colors, np.float32) / 255.0
    out[:, 9:12] = np.asarray(sem, np.float32) / 255.0
    return out


def mesh_edges(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """(E, 2) int64 unique directed edges (both directions) of a triangle mesh."""
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (M, 3), got {f.shape}")
    if len(f) and (f.min() < 0 or f.max() >= n_vertices):
        raise ValueError("faces index vertices out of range")
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)
    e = np.concatenate([e, e[:, ::-1]], axis=0)
    e = e[e[:, 0] != e[:, 1]]
    key = np.unique(e[:, 0] * n_vertices + e[:, 1])
    return np.stack([key // n_vertices, key % n_vertices], axis=1)


def neighbour_lists(faces: np.ndarray, n_vertices: int, k: int = DEFAULT_NEIGHBOURS) -> np.ndarray:
    """(N, k) int32 mesh neighbours of every vertex, padded with -1.

    Vertices with more than k neighbours keep k of them spread evenly over their sorted list,
    so high-valence vertices (fan centres) still see all directions.
    """
    edges = mesh_edges(faces, n_vertices)
    out = np.full((n_vertices, k), -1, dtype=np.int32)
    if len(edges) == 0:
        return out
    src, dst = edges[:, 0], edges[:, 1]
    start = np.searchsorted(src, np.arange(n_vertices))
    degree = np.bincount(src, minlength=n_vertices)
    rank = np.arange(len(src)) - start[src]
    deg_e = degree[src]
    # Each of the k slots takes the neighbour at rank floor(slot * deg / k) when deg > k.
    slot = np.where(deg_e <= k, rank, -1)
    over = deg_e > k
    if np.any(over):
        # slot s takes rank floor(s*deg/k); invert: rank r is chosen iff r == floor(s*deg/k) for some s.
        s = np.ceil(rank[over] * k / deg_e[over]).astype(np.int64)
        chosen = (s < k) & (np.floor(s * deg_e[over] / k).astype(np.int64) == rank[over])
        slot_over = np.where(chosen, s, -1)
        slot[over] = slot_over
    keep = slot >= 0
    out[src[keep], slot[keep]] = dst[keep]
    return out
