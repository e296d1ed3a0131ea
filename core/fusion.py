"""A coloured triangle mesh fused from posed RGB-D frames (a TSDF volume: Open3D's voxel block
grid), for scenes that arrive as a scan rather than a mesh."""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import open3d.core as o3c

from core.geometry import Intrinsics


@dataclass
class FusionConfig:
    """voxel: metres per TSDF voxel; blocks: voxel blocks (16^3 voxels each) the volume may
    hold; truncation: metres of the signed distance kept either side of a surface; max_depth:
    metres past which depth is not integrated (a sensor's far depth is its noisiest); stride:
    every stride-th frame is integrated; min_weight: the integration weight (a frame adds 1) a
    voxel needs for its surface to be kept (below 1: a sparse scan keeps what one frame saw);
    min_component_triangles: connected pieces of fewer triangles than this are dropped
    (floating specks)."""

    voxel: float = 0.02
    blocks: int = 100_000
    truncation: float = 0.08
    max_depth: float = 4.0
    stride: int = 1
    min_weight: float = 0.5
    min_component_triangles: int = 200


def fuse(frames: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], intr: Intrinsics,
         cfg: FusionConfig | None = None,
         progress: Callable[[float], None] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """frames [(colour (H, W, 3) uint8, depth (H, W) float32 metres (0 = none), world_from_camera
    (4, 4))] -> (vertices (N, 3) float32, faces (M, 3) int32, colours (N, 3) uint8) of the
    surface, in the poses' world frame."""
    cfg = cfg or FusionConfig()
    cpu = o3c.Device("CPU:0")
    block = 16
    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),  # type: ignore[arg-type]
        voxel_size=cfg.voxel, block_resolution=block, block_count=cfg.blocks,
        device=cpu)
    kmat = np.array([[intr.fx, 0.0, intr.cx], [0.0, intr.fy, intr.cy], [0.0, 0.0, 1.0]])
    k = o3c.Tensor(kmat, o3c.float64)  # type: ignore[call-overload]
    chosen = list(frames)[:: max(cfg.stride, 1)]
    trunc = cfg.truncation / cfg.voxel
    for i, (color, depth, pose) in enumerate(chosen):
        # depth in millimetres, colour as bytes: the integration kernel's (uint16, uint8) pair
        mm = np.clip(np.rint(np.where(np.isfinite(depth), depth, 0.0) * 1000.0), 0, 65535).astype(np.uint16)
        d = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(mm)))  # type: ignore[call-overload]
        c = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color, dtype=np.uint8)))  # type: ignore[call-overload]
        extrinsic = o3c.Tensor(np.linalg.inv(np.asarray(pose, np.float64)), o3c.float64)  # type: ignore[call-overload]
        coords = grid.compute_unique_block_coordinates(d, k, extrinsic, 1000.0, cfg.max_depth, trunc)
        grid.integrate(coords, d, c, k, extrinsic, 1000.0, cfg.max_depth, trunc)
        if progress is not None and i % 8 == 0:
            progress(0.9 * i / len(chosen))
    mesh = grid.extract_triangle_mesh(weight_threshold=cfg.min_weight).to_legacy()
    if cfg.min_component_triangles and len(mesh.triangles):
        clusters, counts, _ = mesh.cluster_connected_triangles()
        small = np.asarray(counts)[np.asarray(clusters)] < cfg.min_component_triangles
        mesh.remove_triangles_by_mask(small)
        mesh.remove_unreferenced_vertices()
    if progress is not None:
        progress(1.0)
    vertices = np.asarray(mesh.vertices, np.float32)
    faces = np.asarray(mesh.triangles, np.int32)
    colors = np.clip(np.rint(np.asarray(mesh.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
    if len(colors) != len(vertices):
        colors = np.full((len(vertices), 3), 128, np.uint8)
    return vertices, faces, colors


def up_from_poses(poses: np.ndarray) -> np.ndarray:
    """(3,) unit up direction of a scan: against the mean of its cameras' y axes (OpenCV
    cameras: y points down the image, and a hand-held or mounted camera is mostly upright)."""
    down = np.asarray(poses, np.float64)[:, :3, 1].mean(axis=0)
    norm = float(np.linalg.norm(down))
    if norm < 1e-6:
        return np.array([0.0, 0.0, 1.0])
    out: np.ndarray = -down / norm
    return out
