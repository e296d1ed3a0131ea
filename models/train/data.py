"""Training data: per-scene mesh inputs and per-frame net images with their labels, computed
once and cached on disk (label computation and PNG decoding dominate otherwise).
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import numpy as np

from core.mesh import vertex_normals
from core.progress import Progress
from methods.paper.features import DEFAULT_NEIGHBOURS, neighbour_lists, normalisation, vertex_features
from methods.paper.preprocess import prepare_frame
from models.train.labels import DepthTest, FrameLabels, frame_labels
from scenes.dataset import Dataset, SceneMesh, SequenceRef


@dataclass
class SceneData:
    """One scene's reference mesh as the mesh encoder sees it, plus its training frames.

    vertices (N, 3) float32 world; normals (N, 3) float32; features (N, 12) float32 (not
    augmented); neighbours (N, k) int64 (-1 padded); movable (N,) bool; up (3,) in the
    normalised frame (= world up); frames: the cached frames.
    """

    name: str
    vertices: np.ndarray
    normals: np.ndarray
    features: np.ndarray
    neighbours: np.ndarray
    movable: np.ndarray
    up: np.ndarray
    center: np.ndarray
    scale: float
    frames: list[CachedFrame]


@dataclass
class CachedFrame:
    """name; color (288, 512, 3) uint8; depth (288, 512) float16 metres; labels."""

    name: str
    color: np.ndarray
    depth: np.ndarray
    labels: FrameLabels


def mesh_inputs(mesh: SceneMesh, k: int = DEFAULT_NEIGHBOURS) -> dict:
    """Everything the mesh encoder needs of a SceneMesh (the same as the paper method's
    registration computes)."""
    normals = vertex_normals(mesh.vertices, mesh.faces)
    center, scale = normalisation(mesh.vertices)
    feats = vertex_features(mesh.vertices, normals, mesh.colors, mesh.semantic_colors, center, scale)
    nbr = neighbour_lists(mesh.faces, len(mesh.vertices), k).astype(np.int64)
    return dict(normals=normals, features=feats, neighbours=nbr, center=center, scale=scale)


def _cache_path(cache_dir: str, ds: Dataset, seq: SequenceRef, stride: int, n_vertices: int) -> str:
    key = hashlib.sha1(f"{os.path.abspath(ds.root)}|{seq.sequence}|{stride}|{n_vertices}|v1".encode()).hexdigest()[:12]
    return os.path.join(cache_dir, f"{seq.scene}__{seq.sequence}__{key}.npz")


_DEFAULT_TEST = DepthTest()   # frozen: one shared default instance


def cache_sequence(ds: Dataset, seq: SequenceRef, mesh: SceneMesh, stride: int, cache_dir: str,
                   test: DepthTest = _DEFAULT_TEST, max_frames: int | None = None) -> list[CachedFrame]:
    """Net images and labels of one sequence against `mesh` (the scene's reference mesh),
    read from the cache when present."""
    path = _cache_path(cache_dir, ds, seq, stride, len(mesh.vertices))
    if os.path.isfile(path):
        return _read_cache(path)
    names = ds.frame_names(seq)[::stride]
    if max_frames is not None:
        names = names[:max_frames]
    frames: list[CachedFrame] = []
    prog = Progress(len(names), f"labels {seq.sequence}", every=10.0)
    for name in names:
        fr = ds.load_frame(seq, name)
        if fr.world_from_camera is None or not np.all(np.isfinite(fr.world_from_camera)):
            prog.update()
            continue
        nf = prepare_frame(fr.color, fr.depth, fr.intrinsics)
        lab = frame_labels(mesh.vertices, fr.world_from_camera, nf, test)
        frames.append(CachedFrame(name, nf.color, nf.depth.astype(np.float16), lab))
        prog.update()
    os.makedirs(cache_dir, exist_ok=True)
    _write_cache(path, frames)
    return frames


def _write_cache(path: str, frames: list[CachedFrame]) -> None:
    counts = np.array([len(f.labels) for f in frames], np.int64)

    def cat(xs: list[np.ndarray], shape: tuple[int, ...], dt: type) -> np.ndarray:
        return np.concatenate(xs) if xs else np.zeros(shape, dt)

    tmp = path + ".tmp.npz"
    np.savez(tmp, names=np.array([f.name for f in frames]),
             color=np.stack([f.color for f in frames]) if frames else np.zeros((0, 288, 512, 3), np.uint8),
             depth=np.stack([f.depth for f in frames]) if frames else np.zeros((0, 288, 512), np.float16),
             counts=counts,
             vertex=cat([f.labels.vertex for f in frames], (0,), np.int64),
             uv=cat([f.labels.uv for f in frames], (0, 2), np.float32),
             cells=cat([f.labels.cells for f in frames], (0, 7), np.int64),
             offset=cat([f.labels.offset for f in frames], (0, 2), np.float32))
    os.replace(tmp, path)


def _read_cache(path: str) -> list[CachedFrame]:
    with np.load(path) as z:
        starts = np.concatenate([[0], np.cumsum(z["counts"])])
        # each z[key] decodes the whole array again: read every array exactly once
        vertex, uv, cells, offset = z["vertex"], z["uv"], z["cells"], z["offset"]
        color, depth, names = z["color"], z["depth"], z["names"]
        out = []
        for i, name in enumerate(names):
            s, e = starts[i], starts[i + 1]
            out.append(CachedFrame(str(name), color[i], depth[i],
                                   FrameLabels(vertex[s:e], uv[s:e], cells[s:e], offset[s:e])))
    return out


def load_scene(ds: Dataset, scene: str, sequences: list[SequenceRef], stride: int, cache_dir: str,
               k: int = DEFAULT_NEIGHBOURS, max_frames: int | None = None) -> SceneData:
    """The scene's reference mesh inputs and the frames of `sequences` (labels against it)."""
    mesh = ds.reference_mesh(scene)
    inputs = mesh_inputs(mesh, k)
    frames: list[CachedFrame] = []
    for seq in sequences:
        frames.extend(cache_sequence(ds, seq, mesh, stride, cache_dir, max_frames=max_frames))
    up = np.asarray(mesh.up, np.float64)
    return SceneData(scene, np.asarray(mesh.vertices, np.float32), inputs["normals"], inputs["features"],
                     inputs["neighbours"], np.asarray(mesh.movable, bool), up / np.linalg.norm(up),
                     inputs["center"], inputs["scale"], frames)


def layer_plan(neighbours: np.ndarray, wanted: np.ndarray,
               layers: int) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Vertex sets for evaluating a `layers`-deep message-passing network only where it is
    needed for the outputs at `wanted` (sorted unique ids).

    Returns ball (M0,) vertex ids feeding the input layer and, per layer i, (rows, nbr):
    rows (M_{i+1},) positions in set i of the vertices set i+1 computes, nbr (M_{i+1}, k)
    their neighbours as positions in set i (-1 = none). The last set is `wanted`.
    """
    sets = [np.unique(wanted)]
    for _ in range(layers):
        nb = neighbours[sets[0]].reshape(-1)
        sets.insert(0, np.union1d(sets[0], nb[nb >= 0]))
    plan = []
    for i in range(layers):
        src, dst = sets[i], sets[i + 1]
        rows = np.searchsorted(src, dst)
        nb = neighbours[dst]
        pos = np.searchsorted(src, np.maximum(nb, 0))
        plan.append((rows.astype(np.int64), np.where(nb >= 0, pos, -1).astype(np.int64)))
    return sets[0], plan
