"""Kabsch (least-squares rigid alignment of paired 3D points), batched.

`dst = R @ src + t` minimising the (weighted) sum of squared residuals; reflections are
excluded by flipping the last singular vector when det < 0.
"""
from __future__ import annotations

import numpy as np


def kabsch_batched(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Rigid transforms aligning each set of paired points.

    src, dst: (B, K, 3) float, K >= 3 paired points per batch item (e.g. camera and world
    points of one RANSAC hypothesis); weights: (B, K) non-negative or None.
    Returns dst_from_src: (B, 4, 4) float64. Degenerate sets (collinear points) still get a
    proper rotation, but an arbitrary one about the degenerate axis: reject them upstream.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if weights is None:
        w = np.full(src.shape[:2], 1.0 / src.shape[1])
    else:
        w = np.asarray(weights, dtype=np.float64)
        w = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    src_mean = np.einsum("bk,bkd->bd", w, src)
    dst_mean = np.einsum("bk,bkd->bd", w, dst)
    src_c = src - src_mean[:, None, :]
    dst_c = dst - dst_mean[:, None, :]
    cov = np.einsum("bk,bki,bkj->bij", w, src_c, dst_c)  # (B, 3, 3) = sum w src dst^T
    u, _, vt = np.linalg.svd(cov)
    v = np.transpose(vt, (0, 2, 1))
    ut = np.transpose(u, (0, 2, 1))
    det = np.linalg.det(v @ ut)
    fix = np.ones((len(src), 3))
    fix[:, 2] = np.where(det < 0, -1.0, 1.0)
    rot = (v * fix[:, None, :]) @ ut
    out = np.zeros((len(src), 4, 4))
    out[:, :3, :3] = rot
    out[:, :3, 3] = dst_mean - np.einsum("bij,bj->bi", rot, src_mean)
    out[:, 3, 3] = 1.0
    return out


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """dst_from_src (4, 4) float64 for one set of paired points src, dst: (K, 3)."""
    w = None if weights is None else np.asarray(weights)[None]
    out: np.ndarray = kabsch_batched(np.asarray(src)[None], np.asarray(dst)[None], w)[0]
    return out
