"""Write a synthetic dataset in a RIO10-like layout.

```
<root>/manifest.json                      split: training vs held-out scenes, per-sequence split
<root>/seqXX/scene.json                   up, movable (dynamic) class colours, classes, room
<root>/seqXX/seqXX_YY/camera.json         intrinsics + sensor model of the sequence
<root>/seqXX/seqXX_YY/intrinsics.txt      3x3 K (one row per line), then "width height"
<root>/seqXX/seqXX_YY/changes.json        what changed w.r.t. 01, for the configuration and per frame
<root>/seqXX/seqXX_YY/frame-NNNNNN.color.png   (H, W, 3) uint8
<root>/seqXX/seqXX_YY/frame-NNNNNN.depth.png   (H, W) uint16 millimetres, 0 = no measurement
<root>/seqXX/seqXX_YY/frame-NNNNNN.pose.txt    4x4 world_from_camera, OpenCV camera axes, metres
<root>/modelsXX/seqXX_YY/mesh.ply         configuration mesh, vertex colours as scanned (baked light)
<root>/modelsXX/seqXX_YY/semantic.ply     same vertices, class colours
<root>/modelsXX/seqXX_YY/objects.json     every object instance: uid, class, movable, pose
```
Everything is a pure function of (seed, scene index, configuration index), so an interrupted
run resumes by skipping the sequences whose `.complete` marker exists.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np
from PIL import Image

from core.geometry import Intrinsics
from core.progress import Progress
from core.render import MeshRenderer
from scenes.plyio import write_ply
from scenes.synth import looks
from scenes.synth.configurations import (
    Configuration,
    SceneArrays,
    assemble,
    baked_colors,
    changed_configuration,
    reference_configuration,
)
from scenes.synth.objects import CLASSES, dynamic_colors
from scenes.synth.renderer import FrameRenderer, SensorModel
from scenes.synth.rooms import Layout, generate_layout, occupancy
from scenes.synth.trajectories import ViewCheck, densified, envelope_poses, handheld_trajectory, interest_points

# frames between two key poses of a 'tracked' walk
TRACKED_STEP = 12
# the views a camera keeps, by layout kind: across a hall, far walls lie past a depth sensor's
# range, so half of a frame with depth in range will do; a suite's rooms are room-sized, and a
# view through a doorway ends on the next room's walls within range
VIEW_CHECKS = {"room": ViewCheck(), "hall": ViewCheck(min_valid=0.5, max_range=8.0), "suite": ViewCheck()}

FORMAT = "reloc-synth"
UP = [0.0, 0.0, 1.0]


def scene_name(i: int) -> str:
    return f"seq{i:02d}"


def sequence_name(i: int, c: int) -> str:
    return f"seq{i:02d}_{c:02d}"


def split_of_config(c: int) -> str:
    return "train" if c == 1 else "val" if c == 2 else "test"


@dataclass
class SceneSpec:
    layout: Layout
    configs: list[Configuration]


def generate_scene(seed: int, scene_index: int, n_configs: int, kind: str = "room") -> SceneSpec:
    """Layout and configurations 01..n_configs of one scene (pure function of its arguments);
    kind: `rooms.KINDS`."""
    layout = generate_layout(np.random.default_rng([seed, scene_index]), kind=kind)
    ref = reference_configuration(np.random.default_rng([seed, scene_index, 1]), layout)
    configs = [ref]
    for c in range(2, n_configs + 1):
        configs.append(changed_configuration(np.random.default_rng([seed, scene_index, c]), layout, ref, c, 1000 * c))
    return SceneSpec(layout, configs)


def random_intrinsics(rng: np.random.Generator, width: int, height: int) -> Intrinsics:
    """fx in about [450, 650] for a 640 x 480 image (scaled with the longer side, so a
    portrait image is a turned landscape camera), fy within 1 %, principal point within a
    few percent of the centre."""
    fx = rng.uniform(450.0, 650.0) * max(width, height) / 640.0
    fy = fx * (1.0 + rng.normal(0.0, 0.004))
    cx = width / 2 + rng.normal(0.0, 0.012 * width)
    cy = height / 2 + rng.normal(0.0, 0.012 * height)
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), width, height)


def write_mesh_files(folder: str, arrays: SceneArrays, config: Configuration) -> None:
    os.makedirs(folder, exist_ok=True)
    write_ply(os.path.join(folder, "mesh.ply"), arrays.vertices, arrays.faces,
              baked_colors(arrays, config.lighting), arrays.normals)
    write_ply(os.path.join(folder, "semantic.ply"), arrays.vertices, arrays.faces, arrays.semantic, arrays.normals)
    objects = [{"uid": p.uid, "class": p.model.cls, "movable": p.model.movable, "yaw": round(float(p.yaw), 5),
                "position": p.position.round(5).tolist(), "support": p.support,
                "vertices": int(len(p.model.part.vertices))} for p in config.placements]
    _write_json(os.path.join(folder, "objects.json"), {"objects": objects, "lighting": config.lighting.to_json(),
                                                       "vertices": int(len(arrays.vertices)),
                                                       "faces": int(len(arrays.faces))})


def write_frame(folder: str, index: int, color: np.ndarray, depth: np.ndarray, world_from_camera: np.ndarray) -> None:
    stem = os.path.join(folder, f"frame-{index:06d}")
    Image.fromarray(color).save(stem + ".color.png", compress_level=1)
    mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
    Image.fromarray(mm).save(stem + ".depth.png", compress_level=1)
    np.savetxt(stem + ".pose.txt", world_from_camera, fmt="%.8f")


def _write_json(path: str, obj: dict) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1)
    os.replace(tmp, path)


def _face_objects(arrays: SceneArrays) -> np.ndarray:
    return arrays.object_id[arrays.faces[:, 0]]


class SequenceWriter:
    """Renders and writes one configuration's sequence of frames."""

    def __init__(self, spec: SceneSpec, scene_index: int, ref_arrays: SceneArrays, ref_renderer: MeshRenderer,
                 cameras: str = "handheld", kind: str = "room") -> None:
        self.spec, self.scene_index, self.cameras = spec, scene_index, cameras
        self.check = VIEW_CHECKS[kind]
        self.ref_arrays, self.ref_renderer = ref_arrays, ref_renderer
        self.ref_face_obj = _face_objects(ref_arrays)

    def write(self, root: str, c: int, n_frames: int, width: int, height: int, seed: int,
              progress: Progress | None = None) -> dict:
        spec, i = self.spec, self.scene_index
        config = spec.configs[c - 1]
        arrays = self.ref_arrays if c == 1 else assemble(spec.layout, config)
        write_mesh_files(os.path.join(root, f"models{i:02d}", sequence_name(i, c)), arrays, config)
        rng = np.random.default_rng([seed, i, c, 7])
        intr = random_intrinsics(rng, width, height)
        sensor = SensorModel.random(rng)
        renderer = FrameRenderer(arrays, config.lighting, detail_seed=seed * 1000 + i)
        occ = occupancy(spec.layout, config.placements)
        if self.cameras == "envelope" and c > 1:
            poses = envelope_poses(rng, spec.layout.room.height, occ, n_frames, renderer.mesh, intr, self.check)
        elif self.cameras == "tracked" and c > 1:
            # a walk's key poses, TRACKED_STEP frames apart
            keys = handheld_trajectory(rng, (spec.layout.room.width, spec.layout.room.depth), occ,
                                       max(2, -(-n_frames // TRACKED_STEP) + 1), renderer.mesh, intr, self.check,
                                       targets=interest_points(config.placements))
            poses = densified(keys, TRACKED_STEP)[:n_frames]
        else:
            poses = handheld_trajectory(rng, (spec.layout.room.width, spec.layout.room.depth), occ, n_frames,
                                        renderer.mesh, intr, self.check, targets=interest_points(config.placements))
        folder = os.path.join(root, scene_name(i), sequence_name(i, c))
        os.makedirs(folder, exist_ok=True)
        _write_json(os.path.join(folder, "camera.json"), {
            "fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy, "width": intr.width, "height": intr.height,
            "depth_scale": 1000.0, "sensor": sensor.to_json()})
        with open(os.path.join(folder, "intrinsics.txt"), "w") as fh:
            np.savetxt(fh, intr.matrix(), fmt="%.6f")
            fh.write(f"{intr.width} {intr.height}\n")
        face_obj = _face_objects(arrays)
        changed_now = {d["uid"] for key in ("moved", "added", "static_shifted") for d in config.changes[key]}
        removed = {d["uid"] for d in config.changes["removed"]}
        moved_from = {d["uid"] for d in config.changes["moved"] + config.changes["static_shifted"]}
        small = intr.scaled(max(8, width // 4), max(6, height // 4))
        frames = {}
        for k, pose in enumerate(poses):
            out = renderer.render(pose, intr, sensor, rng)
            write_frame(folder, k, out.color, out.depth, pose)
            tri = out.clean.triangle
            seen = set(np.unique(face_obj[tri[tri >= 0]]).tolist())
            record = {"changed_objects_visible": sorted(seen & changed_now)}
            if c > 1:
                now = renderer.mesh.cast(pose, small)
                ref = self.ref_renderer.cast(pose, small)
                hit = np.isfinite(now["depth"])
                differ = hit & ~(np.abs(ref["depth"] - now["depth"]) <= 0.05)
                record["changed_pixel_fraction"] = round(float(differ.sum() / max(hit.sum(), 1)), 4)
                ref_tri = ref["triangle"][ref["triangle"] >= 0]
                ref_seen = set(np.unique(self.ref_face_obj[ref_tri]).tolist())
                record["removed_objects_visible"] = sorted(ref_seen & removed)
                record["moved_objects_old_place_visible"] = sorted(ref_seen & moved_from)
            else:
                record["changed_pixel_fraction"] = 0.0
            frames[f"frame-{k:06d}"] = record
            if progress is not None:
                progress.update(1, sequence_name(i, c))
        _write_json(os.path.join(folder, "changes.json"), {"configuration": config.changes,
                                                           "lighting": config.lighting.to_json(), "frames": frames})
        with open(os.path.join(folder, ".complete"), "w") as fh:
            fh.write(f"{n_frames}\n")
        return {"vertices": int(len(arrays.vertices)), "frames": n_frames}


def write_dataset(root: str, n_scenes: int, n_configs: int, n_frames: int, seed: int, width: int = 640,
                  height: int = 480, held_out: int = 1, log=print, cameras: str = "handheld",
                  kind: str = "room", look: str = "classic") -> dict:
    """Generate (or finish generating) a dataset; returns the manifest. cameras: 'handheld'
    (every sequence walks a handheld path), 'envelope' (configuration 01 does; the changed
    ones are independent poses over the whole envelope, `trajectories.envelope_poses`) or
    'tracked' (the changed ones walk a path sampled at a tracker's rate, `densified`); kind:
    what each scene is, a room, an open-plan hall or a suite of rooms joined by doorways
    (`rooms.KINDS`); look: the palette, texture families and light the rooms are made in
    (`looks.LOOKS`; a folder holds one look)."""
    if n_configs < 2:
        raise ValueError("at least two configurations are needed (01 reference, 02 changed)")
    if look not in looks.LOOKS:
        raise ValueError(f"unknown look {look!r}; looks: {', '.join(looks.LOOKS)}")
    old = os.path.join(root, "manifest.json")
    if os.path.exists(old):
        with open(old) as f:
            was = json.load(f).get("look", "classic")
        if was != look:
            raise ValueError(f"{root} holds a dataset in the look {was!r}, not {look!r}: another folder is needed")
    held_out = min(held_out, max(0, n_scenes - 1))
    os.makedirs(root, exist_ok=True)
    scenes = [scene_name(i) for i in range(1, n_scenes + 1)]
    held = scenes[n_scenes - held_out:] if held_out else []
    manifest = {
        "format": FORMAT, "version": 1, "seed": seed, "cameras": cameras, "kind": kind, "look": look, "width": width,
        "height": height,
        "frames_per_sequence": n_frames,
        "up": UP, "train_scenes": [s for s in scenes if s not in held], "held_out_scenes": held,
        "sequences": {sequence_name(i, c): {"scene": scene_name(i), "split": split_of_config(c),
                                            "held_out": scene_name(i) in held}
                      for i in range(1, n_scenes + 1) for c in range(1, n_configs + 1)},
        "split_rule": "config 01 = train, 02 = val, later = test; held-out scenes are never used for training",
    }
    _write_json(os.path.join(root, "manifest.json"), manifest)
    todo = [(i, c) for i in range(1, n_scenes + 1) for c in range(1, n_configs + 1)
            if not os.path.exists(os.path.join(root, scene_name(i), sequence_name(i, c), ".complete"))]
    done_frames = (n_scenes * n_configs - len(todo)) * n_frames
    progress = Progress(n_scenes * n_configs * n_frames, "synth frames", start=done_frames)
    if not todo:
        log(f"all {n_scenes * n_configs} sequences already complete in {root}")
    # held-out scenes interleaved with training ones, so a partly written set has both
    train_idx = [i for i in range(1, n_scenes + 1) if scene_name(i) not in held]
    held_idx = [i for i in range(1, n_scenes + 1) if scene_name(i) in held]
    order = ([i for pair in zip(train_idx, held_idx, strict=False) for i in pair]
             + train_idx[len(held_idx):] + held_idx[len(train_idx):])
    pending = {i for i, _ in todo}
    # the look is read by the texture and light draws of every scene made here
    with looks.using(look):
        for i in [i for i in order if i in pending]:
            spec = generate_scene(seed, i, n_configs, kind)
            ref_arrays = assemble(spec.layout, spec.configs[0])
            ref_renderer = MeshRenderer(ref_arrays.vertices, ref_arrays.faces)
            r = spec.layout.room
            os.makedirs(os.path.join(root, scene_name(i)), exist_ok=True)
            _write_json(os.path.join(root, scene_name(i), "scene.json"), {
                "scene": scene_name(i), "up": UP, "dynamic_classes": dynamic_colors().tolist(),
                "classes": {k: {"color": list(v[0]), "movable": v[1]} for k, v in CLASSES.items()},
                "room": {"width": round(r.width, 4), "depth": round(r.depth, 4), "height": round(r.height, 4),
                         "spacing": round(r.spacing, 4), "rooms": len(r.zones)},
                "held_out": scene_name(i) in held, "configurations": n_configs})
            writer = SequenceWriter(spec, i, ref_arrays, ref_renderer, cameras, kind)
            for c in [c for j, c in todo if j == i]:
                info = writer.write(root, c, n_frames, width, height, seed, progress)
                log(f"{sequence_name(i, c)}: {info['vertices']} vertices, {n_frames} frames")
    return manifest
