"""`reloc render-bench`: time one 640x480 frame render of a generated room (median over N).

Reports the ray-cast mesh render (`core.render.MeshRenderer.render`: depth, colour,
triangle, normal, vertex maps) and the full synthetic RGB-D frame (`FrameRenderer.render`: the
ray cast plus shading with lights and shadows, camera effects and depth-sensor noise). The
budget (exit code) applies to the full frame, which is what a generated frame costs.
"""
from __future__ import annotations

import os

# OpenBLAS worker threads spin on a shared, busy CPU and make small products much slower;
# open3d's ray casting already uses the cores. Must be set before numpy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import time

import numpy as np

from core.progress import Progress
from scenes.synth.configurations import assemble
from scenes.synth.renderer import FrameRenderer, SensorModel
from scenes.synth.rooms import occupancy
from scenes.synth.trajectories import handheld_trajectory, interest_points
from scenes.synth.writer import generate_scene, random_intrinsics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=30, help="frames to time")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--budget-ms", type=float, default=100.0,
                        help="fail (exit 1) when the median full synthetic frame exceeds this")


def run(args: argparse.Namespace) -> int:
    spec = generate_scene(args.seed, 1, 1)
    arrays = assemble(spec.layout, spec.configs[0])
    rng = np.random.default_rng(args.seed)
    intr = random_intrinsics(rng, args.width, args.height)
    frame_renderer = FrameRenderer(arrays, spec.configs[0].lighting)
    poses = handheld_trajectory(rng, (spec.layout.room.width, spec.layout.room.depth), occupancy(spec.layout),
                                args.runs, frame_renderer.mesh, intr,
                                targets=interest_points(spec.configs[0].placements))
    sensor = SensorModel.random(rng)
    frame_renderer.render(poses[0], intr, sensor, rng)  # warm-up: BVH build, caches
    mesh_ms, frame_ms = [], []
    progress = Progress(args.runs, "render-bench")
    for pose in poses:
        t0 = time.perf_counter()
        frame_renderer.mesh.render(pose, intr)
        t1 = time.perf_counter()
        frame_renderer.render(pose, intr, sensor, rng)
        t2 = time.perf_counter()
        mesh_ms.append((t1 - t0) * 1e3)
        frame_ms.append((t2 - t1) * 1e3)
        progress.update(1)
    med_mesh, med_frame = float(np.median(mesh_ms)), float(np.median(frame_ms))
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"mesh: {len(arrays.vertices)} vertices, {len(arrays.faces)} triangles; image {args.width}x{args.height}; "
          f"{args.runs} runs; load average {load:.2f} on {os.cpu_count()} CPUs")
    print(f"MeshRenderer.render   median {med_mesh:.1f} ms  (p90 {np.percentile(mesh_ms, 90):.1f} ms)")
    print(f"synthetic RGB-D frame median {med_frame:.1f} ms  (p90 {np.percentile(frame_ms, 90):.1f} ms)")
    ok = med_frame <= args.budget_ms
    verdict = "OK" if ok else "OVER BUDGET"
    print(f"{verdict}: median synthetic RGB-D frame {med_frame:.1f} ms vs {args.budget_ms:.0f} ms")
    return 0 if ok else 1
