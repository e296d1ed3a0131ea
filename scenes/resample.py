"""A SceneMesh at another vertex count: what benchmarks (a 60k-vertex scene from a 100k one) and
`reloc eval --mesh-vertices` (a coarser model of the room) register instead of the stored mesh.

Quadric decimation below the source size, midpoint subdivision then decimation above it;
colours, semantic colours and the movable flag of each new vertex come from its nearest source
vertex. Results are cached under `CACHE_DIR` (data/cache/meshes/): decimating some 100k-vertex
rooms takes minutes.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np

from scenes.dataset import SceneMesh

REPO_ROOT = Path(__file__).resolve().parents[1]
CACHE_DIR = REPO_ROOT / "data" / "cache" / "meshes"


def cache_dir() -> Path:
    return CACHE_DIR


def resample_mesh(mesh: SceneMesh, vertices: int, cache_key: str | None = None) -> SceneMesh:
    """The mesh with about `vertices` vertices (within a few percent), attributes carried over
    from the nearest source vertex. Cached on disk when cache_key (a name of the source, such
    as its dataset path and scene) is given."""
    cache = None
    if cache_key:
        key = f"{cache_key}:{len(mesh.vertices)}:{len(mesh.faces)}:{vertices}"
        digest = hashlib.sha1(key.encode()).hexdigest()[:16]
        cache = cache_dir() / f"mesh-{digest}.npz"
        if cache.exists():
            with np.load(cache) as z:
                return SceneMesh(z["vertices"], z["faces"], z["colors"], z["semantic_colors"], z["movable"], z["up"])
    import open3d as o3d
    from scipy.spatial import cKDTree

    o3 = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices.astype(np.float64)),
                                   o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))
    while len(o3.vertices) < vertices:
        o3 = o3.subdivide_midpoint(1)
    for _ in range(3):  # vertex count follows the face count only roughly: correct twice
        n = len(o3.vertices)
        if abs(n - vertices) <= 0.02 * vertices:
            break
        target_faces = int(len(o3.triangles) * vertices / n)
        o3 = o3.simplify_quadric_decimation(target_number_of_triangles=target_faces)
        o3.remove_unreferenced_vertices()
        o3.remove_degenerate_triangles()
    out_v = np.asarray(o3.vertices, np.float32)
    out_f = np.asarray(o3.triangles, np.int32)
    _, nearest = cKDTree(mesh.vertices).query(out_v, k=1)
    out = SceneMesh(out_v, out_f, mesh.colors[nearest], mesh.semantic_colors[nearest], mesh.movable[nearest],
                    np.asarray(mesh.up, np.float64))
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        tmp = cache.with_suffix(f".{os.getpid()}.tmp.npz")
        np.savez(tmp, vertices=out.vertices, faces=out.faces, colors=out.colors,
                 semantic_colors=out.semantic_colors, movable=out.movable, up=out.up)
        os.replace(tmp, cache)   # an interrupted run leaves no half-written cache entry
    return out
