"""A tiny in-memory dataset for the evaluation tests: one room with two boxes (one movable,
moved in the test configuration), frames rendered with core.render at 160 x 120."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from core.geometry import Intrinsics, look_at
from core.render import MeshRenderer
from scenes.dataset import Frame, SceneMesh, SequenceRef

INTR = Intrinsics(120.0, 120.0, 80.0, 60.0, 160, 120)


def _box(size, origin, subdivisions: int) -> o3d.geometry.TriangleMesh:
    box = o3d.geometry.TriangleMesh.create_box(*size)
    box.translate(origin)
    return box.subdivide_midpoint(subdivisions)


def room(moved: bool = False) -> SceneMesh:
    """5 x 4 x 3 m room (z up), a static cabinet and a movable box (moved 1 m when `moved`)."""
    parts = [_box((5.0, 4.0, 3.0), (0.0, 0.0, 0.0), 6), _box((0.6, 1.4, 1.6), (4.0, 2.2, 0.0), 4),
             _box((0.8, 0.6, 0.7), (2.0 if moved else 1.0, 1.0, 0.0), 4)]
    counts = [len(p.vertices) for p in parts]
    mesh = parts[0] + parts[1] + parts[2]
    v = np.asarray(mesh.vertices, dtype=np.float32)
    f = np.asarray(mesh.triangles, dtype=np.int32)
    movable = np.zeros(len(v), bool)
    movable[sum(counts[:2]):] = True
    rng = np.random.default_rng(0)
    # Colour by position so that views differ in appearance, plus speckle.
    colors = np.clip(40 + 40 * v + rng.integers(0, 30, v.shape), 0, 255).astype(np.uint8)
    semantic = np.where(movable[:, None], [200, 0, 0], [0, 0, 200]).astype(np.uint8)
    return SceneMesh(v, f, colors, semantic, movable, np.array([0.0, 0.0, 1.0]))


def poses(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        eye = np.array([rng.uniform(1.5, 3.5), rng.uniform(1.2, 2.8), rng.uniform(1.2, 1.7)])
        target = np.array([rng.uniform(0.5, 4.5), rng.uniform(0.5, 3.5), rng.uniform(0.3, 1.2)])
        out.append(look_at(eye, target, np.array([0.0, 0.0, 1.0])))
    return out


class TinyDataset:
    """Scene 'seq01': reference config seq01_01 (train), changed config seq01_02 (test)."""

    def __init__(self, root: str = "tiny", n_frames: int = 6) -> None:
        self.root = root
        self._mesh = room(False)
        self._changed = room(True)
        self._renderer = MeshRenderer(self._changed.vertices, self._changed.faces, self._changed.colors)
        self._poses = {"seq01_02": poses(n_frames, 1), "seq01_01": poses(n_frames, 2)}

    def sequences(self, split=None, held_out=None):
        seqs = [SequenceRef("seq01", "seq01_01", "train", True), SequenceRef("seq01", "seq01_02", "test", True)]
        return [s for s in seqs if (split is None or s.split == split) and (held_out is None or s.held_out == held_out)]

    def reference_mesh(self, _scene: str) -> SceneMesh:
        return self._mesh

    def sequence_mesh(self, _seq):
        return self._changed

    def frame_names(self, seq):
        return [f"{seq.sequence}/frame-{i:06d}" for i in range(len(self._poses[seq.sequence]))]

    def load_frame(self, seq, name: str) -> Frame:
        i = int(name.rsplit("-", 1)[1])
        pose = self._poses[seq.sequence][i]
        r = self._renderer.render(pose, INTR)
        return Frame(name, r.color, r.depth, INTR, pose)

    def frames(self, seq, stride: int = 1):
        for name in self.frame_names(seq)[::stride]:
            yield self.load_frame(seq, name)

    def dynamic_colors(self, _scene: str) -> np.ndarray:
        return np.array([[200, 0, 0]], np.uint8)
