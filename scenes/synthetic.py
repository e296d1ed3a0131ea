"""Reader of the synthetic layout written by `reloc synth` (see scenes/synth/writer.py)."""
from __future__ import annotations

import functools
import json
import os
from collections.abc import Iterator

import numpy as np

from core.geometry import Intrinsics
from scenes.dataset import Frame, SceneMesh, SequenceRef
from scenes.files import read_color, read_depth, read_pose
from scenes.plyio import read_ply

FORMAT = "reloc-synth"


def is_synthetic(path: str) -> bool:
    manifest = os.path.join(path, "manifest.json")
    if not os.path.isfile(manifest):
        return False
    try:
        with open(manifest) as fh:
            return json.load(fh).get("format") == FORMAT
    except (OSError, ValueError):
        return False


def mesh_from_files(mesh_ply: str, semantic_ply: str, dynamic: np.ndarray, up: np.ndarray) -> SceneMesh:
    """SceneMesh from an appearance PLY and a semantic PLY sharing vertices; a vertex is
    movable when its class colour is one of `dynamic` (K, 3) uint8."""
    mesh = read_ply(mesh_ply)
    sem = read_ply(semantic_ply)
    if len(sem.vertices) != len(mesh.vertices):
        raise ValueError(f"{semantic_ply} has {len(sem.vertices)} vertices, {mesh_ply} has {len(mesh.vertices)}")
    semantic = sem.colors if sem.colors is not None else np.zeros_like(mesh.vertices, dtype=np.uint8)
    return SceneMesh(mesh.vertices, mesh.faces, mesh.colors if mesh.colors is not None else
                     np.full_like(mesh.vertices, 128, dtype=np.uint8), semantic,
                     movable_mask(semantic, dynamic), np.asarray(up, dtype=np.float64))


def movable_mask(semantic: np.ndarray, dynamic: np.ndarray) -> np.ndarray:
    """(N,) bool: rows of `semantic` (N, 3) uint8 equal to any colour of `dynamic` (K, 3)."""
    if len(dynamic) == 0:
        return np.zeros(len(semantic), dtype=bool)

    def key(c: np.ndarray) -> np.ndarray:
        return (c[:, 0].astype(np.int64) << 16) | (c[:, 1].astype(np.int64) << 8) | c[:, 2]

    return np.isin(key(semantic), key(np.asarray(dynamic, dtype=np.uint8)))


class SyntheticDataset:
    """A `scenes.dataset.Dataset` over a folder written by `reloc synth`. Only sequences that
    finished writing (their `.complete` marker exists) are listed, so a set still being
    generated can already be read."""

    def __init__(self, root: str) -> None:
        self.root = root
        with open(os.path.join(root, "manifest.json")) as fh:
            self.manifest = json.load(fh)
        # per-instance caches (functools.lru_cache on the methods would keep every instance alive)
        self.scene_info = functools.lru_cache(maxsize=64)(self._read_scene_info)
        self.intrinsics = functools.lru_cache(maxsize=256)(self._read_intrinsics)
        self._changes = functools.lru_cache(maxsize=256)(self._read_changes)

    # -------------------------------------------------------------- sequences
    def sequences(self, split: str | None = None, held_out: bool | None = None) -> list[SequenceRef]:
        out = []
        for name, info in sorted(self.manifest["sequences"].items()):
            ref = SequenceRef(info["scene"], name, info["split"], bool(info["held_out"]))
            if split is not None and ref.split != split:
                continue
            if held_out is not None and ref.held_out != held_out:
                continue
            if os.path.exists(os.path.join(self._seq_dir(ref), ".complete")):
                out.append(ref)
        return out

    def scenes(self) -> list[str]:
        return sorted({s.scene for s in self.sequences()})

    def _seq_dir(self, seq: SequenceRef) -> str:
        return os.path.join(self.root, seq.scene, seq.sequence)

    def _models_dir(self, scene: str, sequence: str) -> str:
        return os.path.join(self.root, "models" + scene[3:], sequence)

    def _read_scene_info(self, scene: str) -> dict:
        with open(os.path.join(self.root, scene, "scene.json")) as fh:
            return json.load(fh)

    # -------------------------------------------------------------- meshes
    def dynamic_colors(self, scene: str) -> np.ndarray:
        return np.array(self.scene_info(scene)["dynamic_classes"], dtype=np.uint8).reshape(-1, 3)

    def _mesh(self, scene: str, sequence: str) -> SceneMesh:
        folder = self._models_dir(scene, sequence)
        return mesh_from_files(os.path.join(folder, "mesh.ply"), os.path.join(folder, "semantic.ply"),
                               self.dynamic_colors(scene), np.array(self.scene_info(scene)["up"]))

    def reference_mesh(self, scene: str) -> SceneMesh:
        return self._mesh(scene, f"{scene}_01")

    def sequence_mesh(self, seq: SequenceRef) -> SceneMesh | None:
        return self._mesh(seq.scene, seq.sequence)

    def objects(self, seq: SequenceRef) -> dict:
        """Object instances (uid, class, movable, pose) and lighting of the configuration."""
        with open(os.path.join(self._models_dir(seq.scene, seq.sequence), "objects.json")) as fh:
            return json.load(fh)

    # -------------------------------------------------------------- frames
    def _read_intrinsics(self, seq: SequenceRef) -> Intrinsics:
        with open(os.path.join(self._seq_dir(seq), "camera.json")) as fh:
            c = json.load(fh)
        return Intrinsics(float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]),
                          int(c["width"]), int(c["height"]))

    def camera(self, seq: SequenceRef) -> dict:
        """Intrinsics and the sensor-noise parameters the sequence was rendered with."""
        with open(os.path.join(self._seq_dir(seq), "camera.json")) as fh:
            return json.load(fh)

    def _read_changes(self, seq: SequenceRef) -> dict:
        path = os.path.join(self._seq_dir(seq), "changes.json")
        if not os.path.exists(path):
            return {}
        with open(path) as fh:
            return json.load(fh)

    def changes(self, seq: SequenceRef) -> dict:
        """Configuration-level record of what changed w.r.t. 01 (moved/removed/added/...)."""
        return self._changes(seq).get("configuration", {})

    def frame_names(self, seq: SequenceRef) -> list[str]:
        stems = sorted(f[: -len(".color.png")] for f in os.listdir(self._seq_dir(seq)) if f.endswith(".color.png"))
        return [f"{seq.sequence}/{s}" for s in stems]

    def load_frame(self, seq: SequenceRef, name: str) -> Frame:
        stem = name.split("/")[-1]
        base = os.path.join(self._seq_dir(seq), stem)
        changes = self._changes(seq)
        record = dict(changes.get("frames", {}).get(stem, {}))
        if changes:
            record["lighting_changed"] = bool(changes.get("configuration", {}).get("lighting_changed", False))
        return Frame(f"{seq.sequence}/{stem}", read_color(base + ".color.png"), read_depth(base + ".depth.png"),
                     self.intrinsics(seq), read_pose(base + ".pose.txt"), record or None)

    def frames(self, seq: SequenceRef, stride: int = 1) -> Iterator[Frame]:
        for name in self.frame_names(seq)[::max(1, stride)]:
            yield self.load_frame(seq, name)
