"""Ground truth from geometry: which mesh vertices a frame sees, and where.

A vertex is visible when, projected with the frame's true pose into the net image, it lands
inside the image in front of the camera AND the frame's own depth at that pixel agrees with
its depth. The depth test makes vertices of objects that moved since the mesh was made (and
occluded vertices) negatives, which is what the level-0 classifier must learn. Numpy only,
through core/geometry.py.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry import (
    NET_HEIGHT,
    NET_WIDTH,
    NUM_LEVELS,
    cell_of_pixel,
    cell_offset,
    in_image,
    invert_rigid,
    project,
    sample_depth,
    transform_points,
)
from methods.paper.preprocess import NetFrame


@dataclass
class FrameLabels:
    """vertex (P,) int64 visible vertices; uv (P, 2) float32 net-image pixels;
    cells (P, 7) int64 flat cell per level; offset (P, 2) float32 inside the finest cell."""

    vertex: np.ndarray
    uv: np.ndarray
    cells: np.ndarray
    offset: np.ndarray

    def __len__(self) -> int:
        return len(self.vertex)


@dataclass(frozen=True)
class DepthTest:
    """|z_vertex - z_frame| <= absolute + relative * z_vertex passes."""

    absolute: float = 0.05
    relative: float = 0.03
    min_z: float = 0.05


def cells_and_offsets(uv: np.ndarray, width: int = NET_WIDTH,
                      height: int = NET_HEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2) in-image pixels -> (P, 7) cells per level, (P, 2) offsets in the finest cell."""
    cells = np.stack([cell_of_pixel(uv, level, width, height) for level in range(NUM_LEVELS)], axis=1)
    return cells, cell_offset(uv, width, height).astype(np.float32)


def frame_labels(world_vertices: np.ndarray, world_from_camera: np.ndarray, netframe: NetFrame,
                 test: DepthTest = DepthTest()) -> FrameLabels:
    """Labels of one frame. world_vertices: (N, 3) mesh vertices, world frame;
    world_from_camera: (4, 4) the frame's true pose (original camera); netframe: the frame
    as prepare_frame made it (its depth, intrinsics and camera_from_net are used)."""
    world_from_net = world_from_camera @ netframe.camera_from_net
    pts = transform_points(invert_rigid(world_from_net), np.asarray(world_vertices, np.float64))
    uv, z = project(pts, netframe.intrinsics)
    h, w = netframe.depth.shape
    inside = in_image(uv, w, h) & (z > test.min_z)
    idx = np.flatnonzero(inside)
    d = sample_depth(netframe.depth, uv[idx]).astype(np.float64)
    agree = (d > 0) & (np.abs(d - z[idx]) <= test.absolute + test.relative * z[idx])
    idx = idx[agree]
    uv_vis = uv[idx].astype(np.float32)
    cells, offset = cells_and_offsets(uv_vis.astype(np.float64), w, h)
    return FrameLabels(idx.astype(np.int64), uv_vis, cells, offset)
