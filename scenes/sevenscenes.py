"""Reader of the 7-Scenes 'redkitchen' folder (/work/shared/data/7scenes-redkitchen).

One continuous 600-frame sequence of a static scene split into sequences: frames 0-299
'redkitchen_train' (split 'train'), every 10th of those 'redkitchen_val' ('val'), frames
300-599 'redkitchen_test' ('test'). World up is [0, -1, 0]; there are no semantics, so every
vertex is static and the scene has no movable class colours. The scene is never in the
synthetic training sets, but it has a train split, so its sequences are not flagged held-out.
The data are read in place, never copied.
"""
from __future__ import annotations

import os
import re
from collections.abc import Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from core.geometry import Intrinsics
from scenes.dataset import Frame, SceneMesh, SequenceRef
from scenes.files import read_color, read_depth, read_pose
from scenes.plyio import read_ply

SCENE = "redkitchen"
UP = np.array([0.0, -1.0, 0.0])
STATIC_GRAY = np.array([128, 128, 128], dtype=np.uint8)


def is_sevenscenes(path: str) -> bool:
    return (os.path.isdir(os.path.join(path, "frames")) and os.path.isfile(os.path.join(path, "camera-intrinsics.txt"))
            and os.path.isfile(os.path.join(path, "mesh.ply")))


COLOR_F, COLOR_C = 546.0, (317.0, 236.0)   # at 640 x 480
# the colour camera's pose in the depth camera's frame: rotation vector (degrees), metres
COLOR_ROTVEC_DEG, COLOR_T = (-0.74, -0.15, -0.01), (0.015, -0.029, 0.016)


class SevenScenesDataset:
    """A `scenes.dataset.Dataset` over the redkitchen folder."""

    def __init__(self, root: str, split_at: int = 300, val_stride: int = 10) -> None:
        self.root = root
        frames_dir = os.path.join(root, "frames")
        self._indices = sorted(int(m.group(1)) for f in os.listdir(frames_dir)
                               if (m := re.match(r"frame-(\d+)\.color\.jpg$", f)))
        self.split_at, self.val_stride = split_at, val_stride
        k = np.loadtxt(os.path.join(root, "camera-intrinsics.txt"))
        first = read_color(self._path(self._indices[0], "color.jpg"))
        h, w = first.shape[:2]
        self._intr = Intrinsics(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), w, h)
        # the Kinect's colour camera is not the depth camera whose K and poses the files hold:
        # its own K and pose, fitted on the train half
        # (`python -m tools.eval.colour_camera <this folder> --stride 6 --render-match-only`)
        sx, sy = w / 640, h / 480
        self._color_intr = Intrinsics(COLOR_F * sx, COLOR_F * sy, COLOR_C[0] * sx, COLOR_C[1] * sy, w, h)
        self._depth_from_color = np.eye(4)
        self._depth_from_color[:3, :3] = Rotation.from_rotvec(np.radians(COLOR_ROTVEC_DEG)).as_matrix()
        self._depth_from_color[:3, 3] = COLOR_T
        self._mesh: SceneMesh | None = None

    def _path(self, index: int, suffix: str) -> str:
        return os.path.join(self.root, "frames", f"frame-{index:06d}.{suffix}")

    def sequences(self, split: str | None = None, held_out: bool | None = None) -> list[SequenceRef]:
        refs = [SequenceRef(SCENE, f"{SCENE}_{s}", s, False) for s in ("train", "val", "test")]
        return [r for r in refs if (split is None or r.split == split) and (held_out is None or r.held_out == held_out)]

    def _seq_indices(self, seq: SequenceRef) -> list[int]:
        train = [i for i in self._indices if i < self.split_at]
        if seq.split == "train":
            return train
        if seq.split == "val":
            return train[:: self.val_stride]
        return [i for i in self._indices if i >= self.split_at]

    def reference_mesh(self, _scene: str = SCENE) -> SceneMesh:
        if self._mesh is None:
            m = read_ply(os.path.join(self.root, "mesh.ply"))
            n = len(m.vertices)
            colors = m.colors if m.colors is not None else np.tile(STATIC_GRAY, (n, 1))
            self._mesh = SceneMesh(m.vertices, m.faces, colors, np.tile(STATIC_GRAY, (n, 1)), np.zeros(n, dtype=bool),
                                   UP.copy())
        return self._mesh

    def sequence_mesh(self, _seq: SequenceRef) -> SceneMesh | None:
        return self.reference_mesh()  # static scene: every sequence sees the reference

    def dynamic_colors(self, _scene: str = SCENE) -> np.ndarray:
        return np.zeros((0, 3), dtype=np.uint8)

    def frame_names(self, seq: SequenceRef) -> list[str]:
        return [f"{seq.sequence}/frame-{i:06d}" for i in self._seq_indices(seq)]

    def load_frame(self, seq: SequenceRef, name: str) -> Frame:
        index = int(name.split("frame-")[-1])
        color = read_color(self._path(index, "color.jpg"))
        depth = read_depth(self._path(index, "depth.png"), 1000.0, (0, 65535))
        return Frame(f"{seq.sequence}/frame-{index:06d}", color, depth, self._intr,
                     read_pose(self._path(index, "pose.txt")), color_intrinsics=self._color_intr,
                     depth_from_color=self._depth_from_color.copy())

    def frames(self, seq: SequenceRef, stride: int = 1) -> Iterator[Frame]:
        for name in self.frame_names(seq)[::max(1, stride)]:
            yield self.load_frame(seq, name)
