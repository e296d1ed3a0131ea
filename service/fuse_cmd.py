"""`reloc fuse FRAMES --out mesh.ply`: the mesh a registration fuses from an RGB-D scan, offline.

FRAMES is a folder or a .zip / .tar laid out as a registration's `frames` (shared/API.md:
camera.json, frame-NNNNNN.color.png|jpg, .depth.png, .pose.txt). The mesh is written as a PLY
with vertex colours; its up direction (from the cameras) is printed, for the registration's
`up`.
"""
from __future__ import annotations

import argparse
import json
import os
import time


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("frames", help="a scan folder, or a .zip / .tar of one")
    p.add_argument("--out", required=True, help="the mesh to write (.ply)")
    p.add_argument("--stride", type=int, default=1, help="fuse every STRIDE-th frame")
    p.add_argument("--voxel", type=float, default=0.02, help="TSDF voxel, metres")
    p.add_argument("--max-depth", type=float, default=4.0, help="depth past this many metres is not fused")


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import trimesh

    from core.fusion import FusionConfig, fuse, up_from_poses
    from core.progress import Progress
    from service.scene.frames import ArchiveError, read_scan, read_scan_folder

    t0 = time.perf_counter()
    reading = Progress(100, "read frames")
    step = {"done": 0}

    def report(prog: Progress, fraction: float) -> None:
        target = int(round(100 * fraction))
        if target > step["done"]:
            prog.update(target - step["done"])
            step["done"] = target

    try:
        if os.path.isdir(args.frames):
            scan = read_scan_folder(args.frames, lambda f: report(reading, f))
        else:
            with open(args.frames, "rb") as fh:
                scan = read_scan(fh.read(), progress=lambda f: report(reading, f))
    except ArchiveError as exc:
        raise SystemExit(f"{args.frames}: {exc}") from None
    report(reading, 1.0)
    frames = [(f.color, f.depth, f.world_from_camera) for f in scan.frames]
    fusing = Progress(100, "fuse")
    step["done"] = 0
    cfg = FusionConfig(voxel=args.voxel, max_depth=args.max_depth, stride=args.stride)
    vertices, faces, colors = fuse(frames, scan.intrinsics, cfg, lambda f: report(fusing, f))
    report(fusing, 1.0)
    if len(faces) == 0:
        raise SystemExit("the frames fused into no surface: check the poses and the depth scale")
    mesh = trimesh.Trimesh(vertices, faces, vertex_colors=np.c_[colors, np.full(len(colors), 255, np.uint8)],
                           process=False)
    mesh.export(args.out)
    up = up_from_poses(np.stack([f.world_from_camera for f in scan.frames]))
    print(f"wrote {args.out}: {len(vertices)} vertices, {len(faces)} faces from {len(frames[:: max(args.stride, 1)])} "
          f"of {len(frames)} frames in {time.perf_counter() - t0:.1f} s; up (from the cameras) "
          f"{json.dumps([round(float(x), 4) for x in up])}")
    return 0
