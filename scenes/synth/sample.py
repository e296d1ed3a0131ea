"""Write the small committed sample scene (scenes/sample/, at most 5 MB).

`python -m scenes.synth.sample --out scenes/sample` writes:
mesh.ply (reference configuration 01, scanned vertex colours), semantic.ply (same vertices,
class colours), scene.json (up, dynamic class colours, intrinsics, depth scale, what changed)
and frames/frame-NNNNNN.{color.jpg, depth.png, pose.txt}: a dozen frames of configuration 02,
where movable objects have moved and the light differs.
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np
from PIL import Image

from core.geometry import Intrinsics
from scenes.plyio import write_ply
from scenes.synth.configurations import assemble, baked_colors, changed_configuration, reference_configuration
from scenes.synth.objects import dynamic_colors
from scenes.synth.renderer import FrameRenderer, SensorModel
from scenes.synth.rooms import generate_layout, occupancy
from scenes.synth.trajectories import ViewCheck, handheld_trajectory, interest_points
from scenes.synth.writer import UP, random_intrinsics


def write_sample(out: str, seed: int = 8, n_frames: int = 12, target_vertices: int = 26_000) -> dict:
    layout = generate_layout(np.random.default_rng([seed, 1]), min_vertices=25_000, target_vertices=target_vertices,
                             max_size=(4.6, 4.2), max_spacing=0.055)
    ref = reference_configuration(np.random.default_rng([seed, 1, 1]), layout)
    changed = changed_configuration(np.random.default_rng([seed, 1, 2]), layout, ref, 2, 2000)
    ref_arrays, arrays = assemble(layout, ref), assemble(layout, changed)
    os.makedirs(os.path.join(out, "frames"), exist_ok=True)
    write_ply(os.path.join(out, "mesh.ply"), ref_arrays.vertices, ref_arrays.faces,
              baked_colors(ref_arrays, ref.lighting), compact=True)
    write_ply(os.path.join(out, "semantic.ply"), ref_arrays.vertices, ref_arrays.faces, ref_arrays.semantic,
              compact=True)
    rng = np.random.default_rng([seed, 1, 2, 7])
    intr: Intrinsics = random_intrinsics(rng, 640, 480)
    sensor = SensorModel.random(rng)
    # Kinect-v1-like coarse disparity steps: also what keeps the 16-bit PNGs small
    sensor.disparity_step = 0.0028
    renderer = FrameRenderer(arrays, changed.lighting, detail_seed=seed)
    poses = handheld_trajectory(rng, (layout.room.width, layout.room.depth), occupancy(layout, changed.placements),
                                n_frames, renderer.mesh, intr, ViewCheck(min_median=1.5),
                                interest_points(changed.placements))
    for k, pose in enumerate(poses):
        frame = renderer.render(pose, intr, sensor, rng)
        stem = os.path.join(out, "frames", f"frame-{k:06d}")
        Image.fromarray(frame.color).save(stem + ".color.jpg", quality=88)
        Image.fromarray(np.clip(np.round(frame.depth * 1000), 0, 65535).astype(np.uint16)).save(
            stem + ".depth.png", optimize=True)
        np.savetxt(stem + ".pose.txt", pose, fmt="%.8f")
    info = {
        "up": UP, "dynamic_classes": dynamic_colors().tolist(),
        "intrinsics": {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy, "width": intr.width,
                       "height": intr.height},
        "depth_scale": 1000,
        "vertices": int(len(ref_arrays.vertices)), "faces": int(len(ref_arrays.faces)),
        "frames_configuration": 2, "changes": changed.changes, "seed": seed,
        "generator": "python -m scenes.synth.sample --out scenes/sample",
    }
    with open(os.path.join(out, "scene.json"), "w") as fh:
        json.dump(info, fh, indent=1)
    return info


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="scenes/sample")
    parser.add_argument("--seed", type=int, default=8)
    parser.add_argument("--frames", type=int, default=12)
    args = parser.parse_args()
    info = write_sample(args.out, args.seed, args.frames)
    total = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(args.out) for f in fs)
    print(f"{args.out}: {info['vertices']} vertices, {args.frames} frames, {total / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
