"""Ground-truth correspondences, to measure the pose solver apart from the network.

Mesh vertices are projected with the frame's true pose and kept where the frame's depth sees
them (depth test), as a perfect router would find them: the camera point is back-projected
from the measured depth at the vertex's pixel, exactly what `methods/paper/correspond` does
with a routed pixel. Noise (metres, Gaussian per axis, on the camera points) and a ratio of outliers
(world point replaced by a random mesh vertex) make it as hard as wanted.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry import (
    Intrinsics,
    backproject_pixels,
    in_image,
    invert_rigid,
    project,
    sample_depth,
    transform_points,
)


@dataclass
class OracleConfig:
    noise: float = 0.0            # metres, std of Gaussian noise per axis on camera points
    outliers: float = 0.0         # fraction of correspondences with a random world vertex
    max_correspondences: int = 2000
    depth_tolerance: float = 0.05  # metres (plus 2 % of the depth) for the visibility test


@dataclass
class OracleCorrespondences:
    """camera_points (K, 3) camera frame; world_points (K, 3); static (K,) bool; weights (K,);
    vertex_index (K,) int64 of the world points; visible: vertices that passed the depth test."""

    camera_points: np.ndarray
    world_points: np.ndarray
    static: np.ndarray
    weights: np.ndarray
    vertex_index: np.ndarray
    visible: int


def oracle_correspondences(vertices: np.ndarray, static: np.ndarray, depth: np.ndarray, intr: Intrinsics,
                           world_from_camera: np.ndarray, config: OracleConfig | None = None,
                           rng: np.random.Generator | None = None) -> OracleCorrespondences:
    """vertices: (N, 3) world frame of the registered mesh; static: (N,) bool;
    depth: (H, W) metres of the frame (0 = none); world_from_camera: the true pose (4, 4)."""
    cfg = config or OracleConfig()
    rng = rng if rng is not None else np.random.default_rng(0)
    vertices = np.asarray(vertices, dtype=np.float64)
    cam = transform_points(invert_rigid(np.asarray(world_from_camera, dtype=np.float64)), vertices)
    uv, z = project(cam, intr)
    inside = in_image(uv, intr.width, intr.height) & (z > 0)
    idx = np.flatnonzero(inside)
    d = sample_depth(depth, uv[idx]).astype(np.float64)
    seen = (d > 0) & (np.abs(d - z[idx]) < cfg.depth_tolerance + 0.02 * z[idx])
    idx, d = idx[seen], d[seen]
    visible = len(idx)
    if len(idx) > cfg.max_correspondences:
        pick = rng.choice(len(idx), cfg.max_correspondences, replace=False)
        idx, d = idx[pick], d[pick]
    camera_points = backproject_pixels(uv[idx], d, intr)
    if cfg.noise > 0:
        camera_points = camera_points + rng.normal(0.0, cfg.noise, camera_points.shape)
    vertex_index = idx.copy()
    n_bad = int(round(cfg.outliers * len(idx)))
    if n_bad:
        bad = rng.choice(len(idx), n_bad, replace=False)
        vertex_index[bad] = rng.integers(0, len(vertices), n_bad)
    return OracleCorrespondences(camera_points, vertices[vertex_index], np.asarray(static, bool)[vertex_index],
                                 np.ones(len(idx)), vertex_index, visible)
