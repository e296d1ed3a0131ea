"""The mesh a scene is registered from, and the arrays every method reads of it."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SceneMesh:
    """A triangle mesh with per-vertex appearance and semantics.

    vertices: (N, 3) float32 metres, world frame; faces: (M, 3) int32;
    colors: (N, 3) uint8 appearance; semantic_colors: (N, 3) uint8 class colours;
    movable: (N,) bool, True for vertices of movable classes; up: (3,) world up direction.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    semantic_colors: np.ndarray
    movable: np.ndarray
    up: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))



@dataclass
class MeshArrays:
    """The registered mesh as the store keeps it and every method reads it.

    vertices: (N, 3) float32 metres, world frame; faces: (M, 3) int32; normals: (N, 3)
    float32 unit; colors: (N, 3) uint8; static: (N,) bool, False for vertices of movable
    classes; up: (3,) float64 unit, against gravity; semantic_colors: (N, 3) uint8 or None
    (none uploaded), read by the methods' `prepare`, also in the learn job after registration.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    static: np.ndarray
    up: np.ndarray
    semantic_colors: np.ndarray | None = None

    @classmethod
    def of(cls, mesh: SceneMesh) -> MeshArrays:
        vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float32)
        faces = np.ascontiguousarray(mesh.faces, dtype=np.int32)
        n = len(vertices)
        static = np.ones(n, dtype=bool) if mesh.movable is None else ~np.asarray(mesh.movable, dtype=bool)
        return cls(vertices, faces, vertex_normals(vertices, faces), np.ascontiguousarray(mesh.colors, dtype=np.uint8),
                   static, np.asarray(mesh.up, np.float64), mesh.semantic_colors)

    def __len__(self) -> int:
        return len(self.vertices)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) float32 unit area-weighted vertex normals; isolated vertices get (0, 0, 0)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.zeros_like(v)
    for i in range(3):
        np.add.at(out, f[:, i], fn)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(norm > 1e-12, out / np.maximum(norm, 1e-12), 0.0).astype(np.float32)
