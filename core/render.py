"""Ray-cast rendering of a triangle mesh into a pinhole camera (CPU, no display).

Used by the synthetic generator (which adds shading, lighting and sensor noise on top), the
render-and-retrieve baseline and registration-time rendering. Runtime-safe: numpy + open3d.

Rays go through pixel centres (see `core.geometry.pixel_rays`) with camera-frame direction
(x, y, 1); open3d reports the hit distance in units of the direction's length, so the hit
parameter *is* the z-depth in the camera frame, not the ray length.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from core.geometry import Intrinsics, pixel_rays


@dataclass
class Render:
    """One rendered view.

    depth: (H, W) float32 metric z-depth (not ray length), 0 = no hit;
    color: (H, W, 3) uint8 vertex colours interpolated barycentrically (0 where no hit);
    triangle: (H, W) int64 hit triangle id, -1 = no hit;
    normal: (H, W, 3) float32 world-frame unit normals of the hit triangles (0 where no hit);
    vertex: (H, W) int64 nearest vertex (largest barycentric weight) of the hit triangle, -1 = no hit;
    barycentric: (H, W, 3) float32 weights of the hit triangle's three corners (0 where no hit).
    """

    depth: np.ndarray
    color: np.ndarray
    triangle: np.ndarray
    normal: np.ndarray
    vertex: np.ndarray
    barycentric: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: pixels that hit the mesh."""
        return self.triangle >= 0


class MeshRenderer:
    """Build once per mesh, render any number of views.

    vertices: (N, 3) float, metres, world frame; faces: (M, 3) int; colors: (N, 3) uint8
    (or float in [0, 1]) per-vertex colours, optional.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> None:
        vertices = np.asarray(vertices, dtype=np.float32)
        faces = np.asarray(faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices must be (N, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
            raise ValueError(f"faces must be (M, 3) with M > 0, got {faces.shape}")
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError("faces index vertices out of range")
        self.vertices = vertices
        self.faces = faces.astype(np.int64)
        self.colors: np.ndarray | None = None
        if colors is not None:
            colors = np.asarray(colors)
            if colors.shape != vertices.shape:
                raise ValueError(f"colors must be (N, 3) like vertices, got {colors.shape}")
            if colors.dtype != np.uint8:
                colors = np.clip(np.round(colors * 255.0), 0, 255).astype(np.uint8)
            self.colors = colors
        # per-face corner colours: one contiguous gather per pixel instead of three
        self._face_colors = None if self.colors is None else np.take(self.colors, self.faces, axis=0)
        self._scene = o3d.t.geometry.RaycastingScene()
        # open3d's stubs require dtype and device; given a numpy array alone it keeps its dtype, on the CPU
        self._scene.add_triangles(o3d.core.Tensor(vertices),  # type: ignore[call-overload]
                                  o3d.core.Tensor(faces.astype(np.uint32)))  # type: ignore[call-overload]
        self._rays_cache: tuple[Intrinsics, np.ndarray] | None = None

    def cast(self, world_from_camera: np.ndarray, intr: Intrinsics) -> dict[str, np.ndarray]:
        """Raw ray cast, flat over the H*W pixels (row-major): 'depth' (P,) float32 z-depth
        (inf = miss), 'triangle' (P,) int64 (-1 = miss), 'uv' (P, 2) float32 open3d
        barycentric coordinates, 'normal' (P, 3) float32 world-frame normals."""
        if self._rays_cache is None or self._rays_cache[0] != intr:
            self._rays_cache = (intr, pixel_rays(intr).reshape(-1, 3))
        rays_camera = self._rays_cache[1]
        rot = np.asarray(world_from_camera[:3, :3], dtype=np.float32)
        origin = np.asarray(world_from_camera[:3, 3], dtype=np.float32)
        rays = np.empty((len(rays_camera), 6), dtype=np.float32)
        rays[:, :3] = origin
        # matmul written into the ray buffer, faster than einsum here even on the one BLAS thread
        # callers run with (CLIs set OPENBLAS_NUM_THREADS=1, the service limits its threads)
        np.matmul(rays_camera, rot.T, out=rays[:, 3:])
        ans = self._scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t_hit = ans["t_hit"].numpy()
        tri = ans["primitive_ids"].numpy().astype(np.int64)
        tri[~np.isfinite(t_hit)] = -1
        return {"depth": t_hit, "triangle": tri, "uv": ans["primitive_uvs"].numpy(),
                "normal": ans["primitive_normals"].numpy()}

    def _cast_views(self, world_from_camera: np.ndarray, rays_camera: np.ndarray) -> dict[str, o3d.core.Tensor]:
        """open3d's answer for the camera rays (P, 3) of each of the poses (V, 4, 4), V * P rays."""
        poses = np.asarray(world_from_camera, np.float32)
        v, p = len(poses), len(rays_camera)
        rays = np.empty((v, p, 6), np.float32)
        rays[:, :, :3] = poses[:, None, :3, 3]
        # batched matmul, not einsum: a (V, P, 3) einsum here costs as much as the ray cast
        np.matmul(np.asarray(rays_camera, np.float32)[None], poses[:, :3, :3].transpose(0, 2, 1), out=rays[:, :, 3:])
        ans: dict[str, o3d.core.Tensor] = self._scene.cast_rays(o3d.core.Tensor.from_numpy(rays.reshape(-1, 6)))
        return ans

    def depths(self, world_from_camera: np.ndarray, rays_camera: np.ndarray) -> np.ndarray:
        """`cast_many`'s z-depth (V, P) float32 (0 = miss) alone."""
        t_hit = self._cast_views(world_from_camera, rays_camera)["t_hit"].numpy()
        out: np.ndarray = np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)
        return out.reshape(len(world_from_camera), -1)

    def cast_many(self, world_from_camera: np.ndarray, rays_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Many small views in one ray-casting call: poses (V, 4, 4), camera rays (P, 3) with
        z = 1 -> z-depth (V, P) float32 (0 = miss) and colour (V, P, 3) float32 0-255
        (barycentric mix of the vertex colours; 0 without colours)."""
        v, p = len(world_from_camera), len(rays_camera)
        ans = self._cast_views(world_from_camera, rays_camera)
        t_hit = ans["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        depth = np.where(hit, t_hit, 0.0).astype(np.float32).reshape(v, p)  # z = 1 rays: t is z
        color = np.zeros((v * p, 3), np.float32)
        if self._face_colors is not None and hit.any():
            idx = np.flatnonzero(hit)
            tri = ans["primitive_ids"].numpy()[idx].astype(np.int64)
            uv = ans["primitive_uvs"].numpy()[idx]
            fc = np.take(self._face_colors, tri, axis=0).astype(np.float32)  # (H, 3 corners, 3)
            u, w = uv[:, :1], uv[:, 1:]
            color[idx] = fc[:, 0] + u * (fc[:, 1] - fc[:, 0]) + w * (fc[:, 2] - fc[:, 0])
        return depth, color.reshape(v, p, 3)

    def first_hit(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """(N,) float32 hit parameter t along origins (N, 3) + t * directions (N, 3), world
        frame, in units of each direction's length; inf where the ray hits nothing."""
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        t_hit: np.ndarray = self._scene.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy()
        return t_hit

    def first_hit_normals(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`first_hit`'s (N,) hit parameters and (N, 3) float32 unit normals of the faces hit
        (as the faces wind; 0 where the ray hits nothing)."""
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        ans = self._scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t_hit: np.ndarray = ans["t_hit"].numpy()
        normals: np.ndarray = ans["primitive_normals"].numpy()
        return t_hit, normals

    def ray_hits(self, origins: np.ndarray, dirs: np.ndarray, max_range: float = 15.0) -> np.ndarray:
        """(O, D) bool: does the ray from each of origins (O, 3) along each unit direction of
        dirs (D, 3) hit the mesh within max_range metres."""
        t = self.first_hit(np.repeat(origins, len(dirs), axis=0), np.tile(dirs, (len(origins), 1)))
        hits: np.ndarray = (np.isfinite(t) & (t < max_range)).reshape(len(origins), len(dirs))
        return hits

    def render(self, world_from_camera: np.ndarray, intr: Intrinsics, with_vertex: bool = True) -> Render:
        """Render the mesh seen by a camera at `world_from_camera` (4, 4), OpenCV axes.
        `with_vertex=False` skips the nearest-vertex map (left all -1) when it is not needed."""
        raw = self.cast(world_from_camera, intr)
        h, w = intr.height, intr.width
        tri = raw["triangle"]
        hit = tri >= 0
        depth = np.where(hit, raw["depth"], np.float32(0.0)).astype(np.float32, copy=False)
        uv = raw["uv"]
        # open3d's primitive_uvs (u, v) weight corners 1 and 2; corner 0 gets 1 - u - v.
        bary = np.empty((len(tri), 3), dtype=np.float32)
        bary[:, 1:] = uv
        bary[:, 0] = 1.0 - uv[:, 0] - uv[:, 1]
        bary[~hit] = 0.0
        safe_tri = np.where(hit, tri, 0)
        if with_vertex:
            corners = np.take(self.faces, safe_tri, axis=0)
            b0, b1, b2 = bary[:, 0], bary[:, 1], bary[:, 2]
            # the corner of largest weight (ties to the lower index), cheaper than argmax
            vertex = np.where((b1 > b0) & (b1 >= b2), corners[:, 1],
                              np.where((b2 > b0) & (b2 > b1), corners[:, 2], corners[:, 0]))
            vertex[~hit] = -1
        else:
            vertex = np.full(len(tri), -1, dtype=np.int64)
        normal = raw["normal"]
        normal[~hit] = 0.0
        if self._face_colors is not None:
            fc = np.take(self._face_colors, safe_tri, axis=0).astype(np.float32)  # (P, 3 corners, 3)
            mixed = np.einsum("pc,pcd->pd", bary, fc)
            mixed += 0.5
            color = np.clip(mixed, 0, 255).astype(np.uint8)
        else:
            color = np.zeros((len(tri), 3), dtype=np.uint8)
        return Render(depth=depth.reshape(h, w), color=color.reshape(h, w, 3), triangle=tri.reshape(h, w),
                      normal=normal.reshape(h, w, 3), vertex=vertex.reshape(h, w),
                      barycentric=bary.reshape(h, w, 3))
