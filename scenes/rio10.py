"""Reader of the real RIO10 benchmark (Wald et al., ECCV 2020) through the Dataset interface.

Layout read (as published, https://github.com/WaldJohannaU/RIO10#dataformat, and as used by
public loaders):
```
<root>/sceneXX/seqXX/seqXX_YY/frame-NNNNNN.color.jpg           portrait colour, 540 x 960
<root>/sceneXX/seqXX/seqXX_YY/frame-NNNNNN.rendered.depth.png  uint16 millimetres
<root>/sceneXX/seqXX/seqXX_YY/frame-NNNNNN.pose.txt            4x4 camera-to-world (absent
                                                                or non-finite when hidden)
<root>/sceneXX/seqXX/seqXX_YY/camera.yaml                      camera_intrinsics: {width,
                                                                height, model: [fx, fy, cx, cy]}
<root>/sceneXX/modelsXX/seqXX_YY/mesh.obj (+ .mtl, texture)    textured reconstruction
<root>/sceneXX/modelsXX/seqXX_YY/labels.ply                    vertex colours = labels,
                                                                objectId / NYU40 properties
```
Also accepted: `<root>` being one `sceneXX` folder, or holding `seqXX/` directly; models in
`<seq folder parent>/models/seqXX_YY`, `<root>/modelsXX/seqXX_YY`; `intrinsics.txt` (3x3 K,
or fx fy cx cy) instead of camera.yaml. Splits follow RIO10: seqXX_01 train, seqXX_02 val,
later sequences test. Colour stays portrait: the network pre-processing rotates it. Depth
of another resolution is resized (nearest) to the colour image, whose intrinsics apply.
"""
from __future__ import annotations

import functools
import glob
import json
import os
import re
from collections.abc import Iterator

import numpy as np

from core.geometry import Intrinsics
from scenes.dataset import Frame, SceneMesh, SequenceRef
from scenes.files import read_color, read_depth, read_pose, resize_depth_nearest
from scenes.plyio import read_ply

_SEQ = re.compile(r"^seq(\d+)_(\d+)$")
# NYU40 ids of classes that move between RIO10 scans (chair, pillow, clothes, books, paper,
# towel, box, person, lamp, bag, other prop)
MOVABLE_NYU40 = frozenset({5, 18, 21, 23, 26, 27, 29, 31, 35, 37, 40})
GRAY = np.array([128, 128, 128], dtype=np.uint8)


def find_sequence_dirs(root: str) -> dict[str, str]:
    """sequence name -> folder, for folders named seqXX_YY holding *.color.jpg, up to three
    levels below `root`."""
    out: dict[str, str] = {}
    for pattern in ("seq*_*", "seq*/seq*_*", "scene*/seq*/seq*_*"):
        for d in sorted(glob.glob(os.path.join(root, pattern))):
            name = os.path.basename(d)
            if (_SEQ.match(name) and os.path.isdir(d) and name not in out
                    and glob.glob(os.path.join(d, "frame-*.color.jpg"))):
                out[name] = d
    return out


def is_rio10(path: str) -> bool:
    return bool(find_sequence_dirs(path))


def parse_camera_yaml(path: str) -> Intrinsics:
    text = open(path).read()
    model = re.search(r"model\s*:\s*\[([^\]]+)\]", text)
    if model is None:
        raise ValueError(f"{path}: no 'model: [fx, fy, cx, cy]'")
    fx, fy, cx, cy = (float(x) for x in model.group(1).split(",")[:4])
    width = re.search(r"width\s*:\s*(\d+)", text)
    height = re.search(r"height\s*:\s*(\d+)", text)
    if width is None or height is None:
        raise ValueError(f"{path}: no width/height")
    return Intrinsics(fx, fy, cx, cy, int(width.group(1)), int(height.group(1)))


def parse_intrinsics_txt(path: str, width: int, height: int) -> Intrinsics:
    """3x3 K (optionally followed by width height), or 'fx fy cx cy'."""
    vals = np.array(open(path).read().replace(",", " ").split(), dtype=np.float64)
    if vals.size >= 9:
        k = vals[:9].reshape(3, 3)
        if vals.size >= 11:
            width, height = int(vals[9]), int(vals[10])
        return Intrinsics(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), width, height)
    if vals.size >= 4:
        return Intrinsics(float(vals[0]), float(vals[1]), float(vals[2]), float(vals[3]), width, height)
    raise ValueError(f"{path}: cannot read intrinsics")


def split_of(config: int) -> str:
    return "train" if config == 1 else "val" if config == 2 else "test"


class RIO10Dataset:
    """A `scenes.dataset.Dataset` over a RIO10 folder. `held_out` marks every scene as never
    used for training (true for models trained only on synthetic data)."""

    def __init__(self, root: str, held_out: bool = False) -> None:
        self.root = root
        self.held_out = held_out
        self._dirs = find_sequence_dirs(root)
        if not self._dirs:
            raise ValueError(f"{root}: no RIO10 sequence folders (seqXX_YY with *.color.jpg)")
        # per-instance caches (functools.lru_cache on the methods would keep every instance alive)
        self._mesh = functools.lru_cache(maxsize=8)(self._read_mesh)
        self._up = functools.lru_cache(maxsize=64)(self._find_up)
        self.intrinsics = functools.lru_cache(maxsize=256)(self._read_intrinsics)

    def sequences(self, split: str | None = None, held_out: bool | None = None) -> list[SequenceRef]:
        out = []
        for name in sorted(self._dirs):
            m = _SEQ.match(name)
            ref = SequenceRef(f"seq{m.group(1)}", name, split_of(int(m.group(2))), self.held_out)
            if (split is None or ref.split == split) and (held_out is None or ref.held_out == held_out):
                out.append(ref)
        return out

    # -------------------------------------------------------------- meshes
    def _models_dir(self, scene: str, sequence: str) -> str | None:
        num = scene[3:]
        seq_dir = self._dirs.get(sequence) or self._dirs.get(f"{scene}_01")
        cands = []
        if seq_dir is not None:
            parent = os.path.dirname(seq_dir)       # .../seqXX
            grand = os.path.dirname(parent)         # .../sceneXX or root
            cands += [os.path.join(grand, f"models{num}", sequence), os.path.join(parent, "models", sequence),
                      os.path.join(parent, f"models{num}", sequence)]
        cands += [os.path.join(self.root, f"models{num}", sequence),
                  os.path.join(self.root, f"scene{num}", f"models{num}", sequence)]
        for c in cands:
            if os.path.isdir(c):
                return c
        return None

    def _read_mesh(self, scene: str, sequence: str) -> SceneMesh | None:
        folder = self._models_dir(scene, sequence)
        if folder is None:
            return None
        labels = os.path.join(folder, "labels.ply")
        obj = os.path.join(folder, "mesh.obj")
        up = self._up(scene)
        if os.path.exists(labels):
            lab = read_ply(labels)
            n = len(lab.vertices)
            semantic = lab.colors if lab.colors is not None else np.tile(GRAY, (n, 1))
            colors = _appearance_at(obj, lab.vertices) if os.path.exists(obj) else None
            if colors is None:
                colors = np.tile(GRAY, (n, 1))
            movable = self._movable(lab.properties, semantic, scene)
            return SceneMesh(lab.vertices, lab.faces, colors, semantic, movable, up)
        if os.path.exists(obj):
            verts, faces, colors = _load_obj(obj)
            n = len(verts)
            return SceneMesh(verts, faces, colors, np.tile(GRAY, (n, 1)), np.zeros(n, dtype=bool), up)
        return None

    def _movable(self, props: dict[str, np.ndarray], semantic: np.ndarray, scene: str) -> np.ndarray:
        for key in ("NYU40", "nyu40", "nyu40class", "label"):
            if key in props:
                return np.isin(props[key].astype(np.int64), list(MOVABLE_NYU40))
        listed = self._listed_dynamic(scene)
        if listed is not None:
            from scenes.synthetic import movable_mask
            return movable_mask(semantic, listed)
        return np.zeros(len(semantic), dtype=bool)

    def _listed_dynamic(self, scene: str) -> np.ndarray | None:
        for path in (os.path.join(self.root, scene, "scene.json"), os.path.join(self.root, "scene.json")):
            if os.path.exists(path):
                with open(path) as fh:
                    return np.array(json.load(fh).get("dynamic_classes", []), dtype=np.uint8).reshape(-1, 3)
        return None

    def reference_mesh(self, scene: str) -> SceneMesh:
        mesh = self._mesh(scene, f"{scene}_01")
        if mesh is None:
            raise FileNotFoundError(f"no model folder for {scene}_01 under {self.root}")
        return mesh

    def sequence_mesh(self, seq: SequenceRef) -> SceneMesh | None:
        return self._mesh(seq.scene, seq.sequence)

    def dynamic_colors(self, scene: str) -> np.ndarray:
        mesh = self.reference_mesh(scene)
        if not mesh.movable.any():
            return np.zeros((0, 3), dtype=np.uint8)
        return np.unique(mesh.semantic_colors[mesh.movable], axis=0)

    def _find_up(self, scene: str) -> np.ndarray:
        """World up from the reference sequence's camera poses: the mean image-up (-y) axis,
        snapped to a world axis when within 15 degrees."""
        ref = next((s for s in self.sequences() if s.scene == scene and s.split == "train"), None)
        seq = ref or next(s for s in self.sequences() if s.scene == scene)
        names = self.frame_names(seq)
        ups = []
        for name in names[:: max(1, len(names) // 50)]:
            path = os.path.join(self._dirs[seq.sequence], name.split("/")[-1] + ".pose.txt")
            pose = read_pose(path) if os.path.exists(path) else None
            if pose is not None:
                ups.append(-pose[:3, 1])
        if not ups:
            return np.array([0.0, 0.0, 1.0])
        up = np.mean(ups, axis=0)
        up /= np.linalg.norm(up)
        axis = np.zeros(3)
        k = int(np.argmax(np.abs(up)))
        axis[k] = np.sign(up[k])
        return axis if float(up @ axis) > np.cos(np.radians(15)) else up

    # -------------------------------------------------------------- frames
    def _read_intrinsics(self, seq: SequenceRef) -> Intrinsics:
        d = self._dirs[seq.sequence]
        if os.path.exists(os.path.join(d, "camera.yaml")):
            return parse_camera_yaml(os.path.join(d, "camera.yaml"))
        first = sorted(glob.glob(os.path.join(d, "frame-*.color.jpg")))[0]
        h, w = read_color(first).shape[:2]
        for name in ("intrinsics.txt", "camera-intrinsics.txt"):
            if os.path.exists(os.path.join(d, name)):
                return parse_intrinsics_txt(os.path.join(d, name), w, h)
        raise FileNotFoundError(f"{d}: no camera.yaml or intrinsics.txt")

    def frame_names(self, seq: SequenceRef) -> list[str]:
        d = self._dirs[seq.sequence]
        stems = sorted(f[: -len(".color.jpg")] for f in os.listdir(d) if f.endswith(".color.jpg"))
        return [f"{seq.sequence}/{s}" for s in stems]

    def load_frame(self, seq: SequenceRef, name: str) -> Frame:
        stem = name.split("/")[-1]
        base = os.path.join(self._dirs[seq.sequence], stem)
        color = read_color(base + ".color.jpg")
        h, w = color.shape[:2]
        depth_path = base + ".rendered.depth.png"
        if not os.path.exists(depth_path):
            depth_path = base + ".depth.png"
        depth = resize_depth_nearest(read_depth(depth_path), w, h)
        intr = self.intrinsics(seq)
        if (intr.width, intr.height) != (w, h):
            intr = intr.scaled(w, h)
        pose = read_pose(base + ".pose.txt") if os.path.exists(base + ".pose.txt") else None
        return Frame(f"{seq.sequence}/{stem}", color, depth, intr, pose)

    def frames(self, seq: SequenceRef, stride: int = 1) -> Iterator[Frame]:
        for name in self.frame_names(seq)[::max(1, stride)]:
            yield self.load_frame(seq, name)


def _load_obj(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (N, 3) float32, faces (M, 3) int32 and per-vertex colours (N, 3) uint8
    (texture sampled at the vertices' UVs, or vertex colours, or gray)."""
    import trimesh  # only needed for textured meshes

    mesh = trimesh.load(path, process=False, force="mesh")
    verts = np.asarray(mesh.vertices, dtype=np.float32)
    faces = np.asarray(mesh.faces, dtype=np.int32)
    colors = np.tile(GRAY, (len(verts), 1))
    try:
        vc = np.asarray(mesh.visual.to_color().vertex_colors)[:, :3]
        if len(vc) == len(verts):
            colors = vc.astype(np.uint8)
    except Exception:  # noqa: BLE001 - texture missing or unreadable: keep gray
        pass
    return verts, faces, colors


def _appearance_at(obj_path: str, points: np.ndarray) -> np.ndarray | None:
    """Colours of the textured mesh at `points` (N, 3), from its nearest vertices."""
    from scipy.spatial import cKDTree

    verts, _, colors = _load_obj(obj_path)
    if len(verts) == 0:
        return None
    _, idx = cKDTree(verts).query(points, k=1)
    return colors[idx]
