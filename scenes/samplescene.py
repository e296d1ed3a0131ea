"""Reader of the committed sample scene (scenes/sample/): one scene 'sample' whose reference
mesh is configuration 01 and whose dozen frames ('sample_02', split 'test') show a changed
configuration. The sample is never part of any training set, so it is flagged held out."""
from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator

import numpy as np

from core.geometry import Intrinsics
from scenes.dataset import Frame, SceneMesh, SequenceRef
from scenes.files import read_color, read_depth, read_pose
from scenes.synthetic import mesh_from_files

SCENE = "sample"
SEQUENCE = SequenceRef(SCENE, "sample_02", "test", True)


def is_sample(path: str) -> bool:
    return all(os.path.exists(os.path.join(path, n)) for n in ("scene.json", "mesh.ply", "semantic.ply", "frames"))


class SampleDataset:
    """A `scenes.dataset.Dataset` over a sample-scene folder."""

    def __init__(self, root: str) -> None:
        self.root = root
        with open(os.path.join(root, "scene.json")) as fh:
            self.info = json.load(fh)
        i = self.info["intrinsics"]
        self.intrinsics = Intrinsics(float(i["fx"]), float(i["fy"]), float(i["cx"]), float(i["cy"]),
                                     int(i["width"]), int(i["height"]))
        self._mesh: SceneMesh | None = None

    def sequences(self, split: str | None = None, held_out: bool | None = None) -> list[SequenceRef]:
        ok = (split is None or split == SEQUENCE.split) and (held_out is None or held_out == SEQUENCE.held_out)
        return [SEQUENCE] if ok else []

    def reference_mesh(self, _scene: str = SCENE) -> SceneMesh:
        if self._mesh is None:
            self._mesh = mesh_from_files(os.path.join(self.root, "mesh.ply"), os.path.join(self.root, "semantic.ply"),
                                         self.dynamic_colors(), np.array(self.info["up"], dtype=np.float64))
        return self._mesh

    def sequence_mesh(self, _seq: SequenceRef) -> SceneMesh | None:
        return None

    def dynamic_colors(self, _scene: str = SCENE) -> np.ndarray:
        return np.array(self.info["dynamic_classes"], dtype=np.uint8).reshape(-1, 3)

    def frame_names(self, seq: SequenceRef = SEQUENCE) -> list[str]:
        stems = sorted(m.group(1) for f in os.listdir(os.path.join(self.root, "frames"))
                       if (m := re.match(r"(frame-\d+)\.depth\.png$", f)))
        return [f"{seq.sequence}/{s}" for s in stems]

    def load_frame(self, seq: SequenceRef, name: str) -> Frame:
        base = os.path.join(self.root, "frames", name.split("/")[-1])
        color_path = base + ".color.jpg" if os.path.exists(base + ".color.jpg") else base + ".color.png"
        depth = read_depth(base + ".depth.png", float(self.info.get("depth_scale", 1000)))
        return Frame(f"{seq.sequence}/{name.split('/')[-1]}", read_color(color_path), depth, self.intrinsics,
                     read_pose(base + ".pose.txt"), {"configuration": self.info.get("changes")})

    def frames(self, seq: SequenceRef = SEQUENCE, stride: int = 1) -> Iterator[Frame]:
        for name in self.frame_names(seq)[::max(1, stride)]:
            yield self.load_frame(seq, name)
