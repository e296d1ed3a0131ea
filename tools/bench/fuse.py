"""`reloc bench fuse`: a scene registered from an RGB-D scan (a `frames` archive, no mesh)
against the same scene registered from its shipped mesh.

The dataset's frames (every `--stride`-th, all splits, in order) are packed as a registration's
`frames` archive (camera.json, JPEG colour, 16-bit PNG depth in millimetres, poses) and
registered in process exactly as `PUT /admin/scenes` does it (the registration job: archive
checks, decoding, TSDF fusion, the methods' preparation), timed. Then the test split's frames
are localised against the fused scene and against the shipped mesh's, and Pose(5 cm, 5 deg) of
both is reported.

    reloc bench fuse --data ../shared/data/7scenes-redkitchen --stride 2 --out fuse.json
"""
from __future__ import annotations

import argparse
import io
import json
import time
import zipfile

import numpy as np

from tools.bench import common


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--scene", help="scene of the dataset (default: its first)")
    p.add_argument("--stride", type=int, default=2, help="every STRIDE-th frame goes into the archive")
    p.add_argument("--test-stride", type=int, default=1, help="every STRIDE-th test frame is localised")
    common.add_method_arguments(p)
    p.add_argument("--out", help="also write the figures as JSON here")


def archive(frames: list, depth_scale: float = 1000.0) -> bytes:
    """A registration's frames archive (.zip, stored) of dataset frames with poses."""
    from PIL import Image

    intr = frames[0].intrinsics
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("camera.json", json.dumps({"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy,
                                               "width": intr.width, "height": intr.height,
                                               "depth_scale": depth_scale}))
        for i, f in enumerate(frames):
            color, depth = io.BytesIO(), io.BytesIO()
            Image.fromarray(f.color).save(color, format="JPEG", quality=95)
            mm = np.clip(np.rint(np.nan_to_num(f.depth) * depth_scale), 0, 65535).astype(np.uint16)
            Image.fromarray(mm).save(depth, format="PNG")
            zf.writestr(f"frame-{i:06d}.color.jpg", color.getvalue())
            zf.writestr(f"frame-{i:06d}.depth.png", depth.getvalue())
            zf.writestr(f"frame-{i:06d}.pose.txt",
                        "\n".join(" ".join(f"{x:.9f}" for x in row) for row in f.world_from_camera))
    return buf.getvalue()


def run(args: argparse.Namespace) -> int:
    from core.geometry import rotation_error_deg
    from core.progress import Progress
    from scenes import open_dataset
    from service.jobs import Tracker, Upload
    from service.runtime import Runtime
    from service.scene.registration import prepare_record
    from service.store.memory import MemoryStore
    from tools.bench.solver import single_threaded_blas

    single_threaded_blas()
    info = common.announce_machine()
    ds = open_dataset(args.data)
    seqs = ds.sequences()
    scene = args.scene or seqs[0].scene
    # every recorded frame once (a dataset's splits may share frames), in order, then the stride
    recorded: dict[str, object] = {}
    for s in seqs:
        if s.scene == scene:
            for name in ds.frame_names(s):
                recorded.setdefault(name.rsplit("/", 1)[-1], (s, name))
    scan = [f for key in sorted(recorded)[:: args.stride]
            for f in [ds.load_frame(*recorded[key])] if f.world_from_camera is not None]
    tests = [f for s in ds.sequences("test") if s.scene == scene for f in ds.frames(s, args.test_stride)]
    t0 = time.perf_counter()
    blob = archive(scan)
    print(f"scan: {len(scan)} frames of {scene} (one in {args.stride} of {len(recorded)}) -> "
          f"{len(blob) / 2 ** 20:.0f} MiB archive in {time.perf_counter() - t0:.1f} s; {len(tests)} test frames")
    settings = common.method_settings(args, store="memory", sample_scene=False, workers=1)
    runtime = Runtime(settings, MemoryStore(), {})
    try:
        steps: list[tuple[float, float]] = []
        t0 = time.perf_counter()
        fused, _ = runtime.registrar.register(Upload("fused", None, frames=blob),
                                              Tracker(lambda p, eta: steps.append((p, eta))))
        register_s = time.perf_counter() - t0
        print(f"registered from the scan in {register_s:.1f} s: {fused['vertices']} vertices, {fused['faces']} faces")
        shipped = prepare_record(ds.reference_mesh(scene), list(runtime.methods.values()), "shipped")
        runtime.store.put(shipped)
        prog = Progress(2 * len(tests), "bench fuse")
        right: dict[str, list[bool]] = {"fused": [], "shipped": []}
        missed: dict[str, list[dict]] = {"fused": [], "shipped": []}
        for name in right:
            for k, f in enumerate(tests):
                rgb, depth = common.frame_bytes(f)
                i = f.intrinsics
                out = runtime.localize_sync(name, rgb, depth, i.fx, i.fy, i.cx, i.cy, 1000.0)
                pose, gt = out["pose"], f.world_from_camera
                t_err = r_err = float("inf")
                if pose is not None:
                    t_err = float(np.linalg.norm(np.asarray(pose)[:3, 3] - gt[:3, 3]))
                    r_err = rotation_error_deg(np.asarray(pose)[:3, :3], gt[:3, :3])
                right[name].append(t_err <= 0.05 and r_err <= 5.0)
                if not right[name][-1]:
                    missed[name].append({"test_frame": k, "translation_m": t_err, "rotation_deg": r_err,
                                         "status": out["status"]})
                prog.update(1, name)
    finally:
        runtime.close()
    figures = {"machine": info, "scene": scene, "scan_frames": len(scan), "archive_mib": len(blob) / 2 ** 20,
               "register_s": register_s, "fused_vertices": int(fused["vertices"]), "fused_faces": int(fused["faces"]),
               "test_frames": len(tests), "method": args.method,
               "pose_5cm_5deg": {k: float(np.mean(v)) for k, v in right.items()}, "missed": missed}
    print(f"Pose(5 cm, 5 deg) over {len(tests)} test frames: fused {figures['pose_5cm_5deg']['fused']:.3f}, "
          f"shipped mesh {figures['pose_5cm_5deg']['shipped']:.3f}")
    for name, frames in missed.items():
        for m in frames:
            print(f"  {name} misses test frame {m['test_frame']}: {100 * m['translation_m']:.1f} cm, "
                  f"{m['rotation_deg']:.1f} deg, {m['status']}")
    common.write_json(args.out, figures)
    return 0
