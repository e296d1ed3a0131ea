"""`reloc bench track`: tracking with a prior, frame after frame, against the global search.

A scene is registered in process for the method flags (as `reloc bench stages` does), then its
query frames go through the worker's own path (`Runtime.localize_sync`: decode, the method,
the answer) in their recorded order, three times:
1. global: no prior;
2. tracked: each frame carries the previous frame's answer as its prior (none for the first
   frame, nor after a frame without an 'ok' answer), as a client tracking at the frames' rate
   sends it;
3. wrong prior: each frame's true pose moved 1 m and turned 45 degrees as the prior, which
   must leave every answer the global one.
It reports latency (median, p95), Pose(5 cm, 5 deg) of each pass, the share of tracked answers
that came from the prior, and how many wrong-prior answers differ from the global ones.

    reloc bench track --data data/heldout --scene seq02 --out track.json
    reloc bench track --data ../shared/data/7scenes-redkitchen --stride 3 --out track-kitchen.json
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from tools.bench import common


def add_arguments(p: argparse.ArgumentParser) -> None:
    common.add_common_arguments(p)
    common.add_method_arguments(p)
    p.add_argument("--frames", type=int, default=60, help="query frames, in their recorded order")
    p.add_argument("--stride", type=int, default=1,
                   help="every STRIDE-th recorded frame (3: a 30 Hz recording as 10 Hz queries)")
    p.add_argument("--wrong-m", type=float, default=1.0, help="metres the wrong prior is moved")
    p.add_argument("--wrong-deg", type=float, default=45.0, help="degrees the wrong prior is turned")


def wrong_prior(pose: np.ndarray, metres: float, degrees: float) -> np.ndarray:
    """pose moved `metres` along its camera x axis and turned `degrees` about its y axis."""
    a = np.radians(degrees)
    r = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    out = pose.copy()
    out[:3, :3] = pose[:3, :3] @ r
    out[:3, 3] += metres * pose[:3, 0]
    return out


def right(pose: list | None, gt: np.ndarray | None) -> bool:
    from core.geometry import rotation_error_deg

    if pose is None or gt is None:
        return False
    p = np.asarray(pose)
    return bool(np.linalg.norm(p[:3, 3] - gt[:3, 3]) <= 0.05 and rotation_error_deg(p[:3, :3], gt[:3, :3]) <= 5.0)


def run(args: argparse.Namespace) -> int:
    from core.progress import Progress
    from methods.base import Prior
    from service.runtime import Runtime
    from service.scene.registration import prepare_record
    from service.store.memory import MemoryStore
    from tools.bench.solver import single_threaded_blas

    single_threaded_blas()
    info = common.announce_machine()
    bench = common.load_bench_scene(args.data, args.scene, args.vertices, max_frames=args.frames * args.stride)
    bench.frames = bench.frames[:: args.stride]
    settings = common.method_settings(args, store="memory", sample_scene=False, models_dir=args.models_dir,
                                      workers=1)
    runtime = Runtime(settings, MemoryStore(), {})
    print(f"scene: {bench.source} -> {len(bench.mesh.vertices)} vertices; {len(bench.frames)} frames in order; "
          f"method {args.method}")
    passes = ("global", "tracked", "wrong_prior")
    answers: dict[str, list[dict]] = {k: [] for k in passes}
    times: dict[str, list[float]] = {k: [] for k in passes}
    try:
        record = prepare_record(bench.mesh, list(runtime.methods.values()), "bench", "")
        runtime.store.put(record)
        uploads = [common.frame_bytes(f) for f in bench.frames]
        prog = Progress(len(passes) * len(uploads) + 1, "bench track")
        warm = bench.frames[0].intrinsics
        runtime.localize_sync("bench", *uploads[0], warm.fx, warm.fy, warm.cx, warm.cy, 1000.0)
        prog.update()
        for name in passes:
            previous: dict | None = None
            for f, (rgb, depth) in zip(bench.frames, uploads, strict=True):
                prior = None
                if name == "tracked" and previous is not None and previous["status"] == "ok":
                    prior = Prior(np.asarray(previous["pose"]))
                elif name == "wrong_prior" and f.world_from_camera is not None:
                    prior = Prior(wrong_prior(f.world_from_camera, args.wrong_m, args.wrong_deg))
                i = f.intrinsics
                t = time.perf_counter()
                out = runtime.localize_sync("bench", rgb, depth, i.fx, i.fy, i.cx, i.cy, 1000.0, None, None, prior)
                times[name].append((time.perf_counter() - t) * 1000.0)
                answers[name].append(out)
                previous = out
                prog.update(1, name)
    finally:
        runtime.close()
    gts = [f.world_from_camera for f in bench.frames]
    figures: dict = {"machine": info, "scene": {"source": bench.source, "vertices": int(len(bench.mesh.vertices)),
                                                "frames": len(bench.frames)}, "method": args.method}
    for name in passes:
        ok = [right(a["pose"], g) for a, g in zip(answers[name], gts, strict=True)]
        figures[name] = {"ms": common.summarise(times[name]), "pose_5cm_5deg": float(np.mean(ok)),
                         "right": int(np.sum(ok)),
                         "from_prior": float(np.mean([bool(a.get("from_prior")) for a in answers[name]]))}
    changed = sum(not _same(a, b) for a, b in zip(answers["wrong_prior"], answers["global"], strict=True))
    figures["wrong_prior"]["answers_changed"] = int(changed)
    tracked = [t for t, a in zip(times["tracked"], answers["tracked"], strict=True) if a.get("from_prior")]
    figures["tracked"]["ms_from_prior"] = common.summarise(tracked)
    _report(figures, args)
    common.write_json(args.out, figures)
    return 0


def _same(a: dict, b: dict) -> bool:
    if (a["pose"] is None) != (b["pose"] is None):
        return False
    return a["pose"] is None or bool(np.allclose(a["pose"], b["pose"], atol=1e-6))


def _report(figures: dict, args: argparse.Namespace) -> None:
    rows = []
    for name in ("global", "tracked", "wrong_prior"):
        f = figures[name]
        rows.append([name, f["ms"]["median"], f["ms"]["p95"], f["pose_5cm_5deg"], f["from_prior"]])
    print(common.table(["pass", "median ms", "p95 ms", "Pose(5cm,5deg)", "from prior"], rows))
    fp = figures["tracked"]["ms_from_prior"]
    print(f"tracked answers from the prior: median {fp['median']:.1f} ms, p95 {fp['p95']:.1f} ms ({fp['n']} frames)")
    print(f"prior {args.wrong_m} m and {args.wrong_deg} deg off: {figures['wrong_prior']['answers_changed']} of "
          f"{figures['scene']['frames']} answers differ from the global search's")
