"""Routed vertices + the frame's depth -> 3D-3D correspondences for the pose solver."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry import backproject_pixels, sample_depth, transform_points
from methods.paper.preprocess import NetFrame
from methods.paper.routing import Routed


@dataclass
class Correspondences:
    """camera_points (K, 3) float64 metres in the ORIGINAL camera frame (camera_from_net
    applied); world_points (K, 3) float64 mesh frame; static (K,) bool (vertex of a static
    class); weights (K,) float32 routing confidence; vertex_index (K,) int64."""

    camera_points: np.ndarray
    world_points: np.ndarray
    static: np.ndarray
    weights: np.ndarray
    vertex_index: np.ndarray

    def __len__(self) -> int:
        return len(self.vertex_index)


def correspondences(routed: Routed, netframe: NetFrame, world_vertices: np.ndarray,
                    static: np.ndarray) -> Correspondences:
    """Lift each routed pixel with the frame's depth (nearest pixel of the net-size depth map);
    hypotheses landing on missing depth are dropped.

    world_vertices: (N, 3) scene vertices, world frame; static: (N,) bool.
    """
    z = sample_depth(netframe.depth, routed.uv.astype(np.float64))
    ok = z > 0
    net_points = backproject_pixels(routed.uv[ok].astype(np.float64), z[ok].astype(np.float64),
                                    netframe.intrinsics)
    camera_points = transform_points(netframe.camera_from_net, net_points)
    idx = routed.vertex_index[ok]
    # gather first, then widen: converting the whole (N, 3) scene array per request is a copy
    return Correspondences(camera_points, np.asarray(world_vertices)[idx].astype(np.float64),
                           np.asarray(static, bool)[idx], routed.confidence[ok].astype(np.float32), idx)
