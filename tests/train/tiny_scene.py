"""A tiny generated scene for the training tests: a box room with two boxes on the floor,
vertex colours from smooth patterns, frames rendered with the shared MeshRenderer; the
second configuration moves one box (so its reference vertices become negatives)."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import trimesh

from core.geometry import Intrinsics, look_at
from core.render import MeshRenderer
from scenes.dataset import Frame, SceneMesh, SequenceRef

INTR = Intrinsics(320.0, 320.0, 160.0, 120.0, 320, 240)


def _box(extent, center, subdiv: int, inward: bool) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=extent)
    for _ in range(subdiv):
        m = m.subdivide()
    m.apply_translation(center)
    if inward:
        m.invert()
    return m


def _mesh(box_pos: np.ndarray) -> SceneMesh:
    room = _box([4.0, 3.0, 2.5], [0, 0, 1.25], 4, inward=True)
    a = _box([0.6, 0.6, 0.6], [box_pos[0], box_pos[1], 0.3], 2, inward=False)
    b = _box([0.4, 0.8, 1.0], [1.2, 0.9, 0.5], 2, inward=False)
    parts = [room, a, b]
    v = np.concatenate([p.vertices for p in parts]).astype(np.float32)
    offs = np.cumsum([0] + [len(p.vertices) for p in parts])
    f = np.concatenate([p.faces + o for p, o in zip(parts, offs[:-1], strict=True)]).astype(np.int32)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    col = np.stack([0.5 + 0.5 * np.sin(3 * x + 1), 0.5 + 0.5 * np.sin(4 * y), 0.5 + 0.5 * np.cos(5 * z)], 1)
    col = (col * 255).astype(np.uint8)
    sem = np.zeros_like(col)
    movable = np.zeros(len(v), bool)
    movable[offs[1]:offs[2]] = True
    sem[movable] = (200, 30, 30)
    sem[~movable] = (30, 30, 200)
    return SceneMesh(v, f, col, sem, movable, np.array([0.0, 0.0, 1.0]))


class TinyDataset:
    """One scene 'tiny' with a 'train' sequence (config 01) and a 'val' sequence (box moved)."""

    def __init__(self, frames_per_sequence: int = 6, seed: int = 0) -> None:
        self.root = f"memory://tiny/{frames_per_sequence}/{seed}"
        self._n = frames_per_sequence
        self._seed = seed
        self._meshes = {"tiny_01": _mesh(np.array([-1.0, -0.5])), "tiny_02": _mesh(np.array([-0.2, 0.6]))}
        self._seqs = [SequenceRef("tiny", "tiny_01", "train"), SequenceRef("tiny", "tiny_02", "val")]

    def sequences(self, split=None, **_kwargs):
        # held_out= (by keyword) is accepted and ignored: the tiny scene holds nothing out
        return [s for s in self._seqs if split is None or s.split == split]

    def reference_mesh(self, _scene: str) -> SceneMesh:
        return self._meshes["tiny_01"]

    def sequence_mesh(self, seq: SequenceRef) -> SceneMesh:
        return self._meshes[seq.sequence]

    def frame_names(self, seq: SequenceRef) -> list[str]:
        return [f"{seq.sequence}/frame-{i:06d}" for i in range(self._n)]

    def pose(self, seq: SequenceRef, i: int) -> np.ndarray:
        rng = np.random.default_rng(self._seed * 1000 + i + (0 if seq.split == "train" else 500))
        eye = np.array([rng.uniform(-1.2, 1.2), rng.uniform(-0.9, 0.9), rng.uniform(1.2, 1.8)])
        target = np.array([rng.uniform(-2, 2), rng.uniform(-1.5, 1.5), rng.uniform(0.3, 1.2)])
        return look_at(eye, target, np.array([0.0, 0.0, 1.0]))

    def load_frame(self, seq: SequenceRef, name: str) -> Frame:
        i = int(name.rsplit("-", 1)[1])
        mesh = self._meshes[seq.sequence]
        pose = self.pose(seq, i)
        r = MeshRenderer(mesh.vertices, mesh.faces, mesh.colors).render(pose, INTR)
        return Frame(name, r.color, r.depth.astype(np.float32), INTR, pose)

    def frames(self, seq: SequenceRef, stride: int = 1) -> Iterator[Frame]:
        for name in self.frame_names(seq)[::stride]:
            yield self.load_frame(seq, name)

    def dynamic_colors(self, _scene: str) -> np.ndarray:
        return np.array([[200, 30, 30]], np.uint8)
