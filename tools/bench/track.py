"""`reloc bench track`: tracking with a prior, frame after frame, against the global search.

A scene is registered in process for the method flags (as `reloc bench stages` does), then its
query frames go through the worker's own path (`Runtime.localize_sync`: decode, the method,
the answer) in their recorded order, three times:
1. global: no prior;
2. tracked: each frame carries the last 'ok' answer as its prior (none before the first),
   as a client tracking at the frames' rate sends it: the previous frame's answer, or an
   earlier one when the previous frame's was not 'ok' (a 'limited' pose may be wrong, and a
   prior near a wrong pose can verify there);
3. wrong prior: each frame's true pose moved 1 m and turned 45 degrees as the prior, which
   must leave every answer the global one.
With --http the same passes go through `reloc serve` (one worker) and `reloc.client`, timed at
the client. It reports latency (median, p95), Pose(5 cm, 5 deg) of each pass, the share of tracked answers
that came from the prior, and how many wrong-prior answers differ from the global ones.

    reloc bench track --data data/heldout --scene seq02 --out track.json
    reloc bench track --data ../shared/data/7scenes-redkitchen --stride 3 --out track-kitchen.json
"""
from __future__ import annotations

import argparse
import time
from collections.abc import Callable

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
    p.add_argument("--http", action="store_true",
                   help="through `reloc serve` (one worker) and reloc.client instead of in process")
    p.add_argument("--log", help="with --http: the server's log file (default: a temporary file)")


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
    from tools.bench.solver import single_threaded_blas

    single_threaded_blas()
    info = common.announce_machine()
    bench = common.load_bench_scene(args.data, args.scene, args.vertices, max_frames=args.frames * args.stride)
    bench.frames = bench.frames[:: args.stride]
    uploads = [common.frame_bytes(f) for f in bench.frames]
    print(f"scene: {bench.source} -> {len(bench.mesh.vertices)} vertices; {len(bench.frames)} frames in order; "
          f"method {args.method}; {'over HTTP' if args.http else 'in process'}")
    answers, times = (_over_http if args.http else _in_process)(args, bench, uploads)
    info["reference_ms_at_end"] = common.reference_ms()
    gts = [f.world_from_camera for f in bench.frames]
    figures: dict = {"machine": info, "scene": {"source": bench.source, "vertices": int(len(bench.mesh.vertices)),
                                                "frames": len(bench.frames)}, "method": args.method,
                     "http": bool(args.http), "step": _steps(gts)}
    for name in PASSES:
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


PASSES = ("global", "tracked", "wrong_prior")
Ask = Callable[[int, "np.ndarray | None"], dict]


def _passes(bench, ask: Ask, args: argparse.Namespace) -> tuple[dict[str, list[dict]], dict[str, list[float]]]:
    """The three passes over the frames in order; ask(i, prior pose or None) answers frame i."""
    from core.progress import Progress

    answers: dict[str, list[dict]] = {k: [] for k in PASSES}
    times: dict[str, list[float]] = {k: [] for k in PASSES}
    prog = Progress(len(PASSES) * len(bench.frames) + 1, "bench track")
    ask(0, None)   # the scene loaded, the caches warm
    prog.update()
    for name in PASSES:
        last_ok: dict | None = None
        for i, f in enumerate(bench.frames):
            prior = None
            if name == "tracked" and last_ok is not None:
                prior = np.asarray(last_ok["pose"])
            elif name == "wrong_prior" and f.world_from_camera is not None:
                prior = wrong_prior(f.world_from_camera, args.wrong_m, args.wrong_deg)
            t = time.perf_counter()
            out = ask(i, prior)
            times[name].append((time.perf_counter() - t) * 1000.0)
            answers[name].append(out)
            if out["status"] == "ok":
                last_ok = out
            prog.update(1, name)
    return answers, times


def _in_process(args: argparse.Namespace, bench, uploads) -> tuple[dict, dict]:
    """The passes through the worker's own path (Runtime.localize_sync), no HTTP."""
    from methods.base import Prior
    from service.runtime import Runtime
    from service.scene.registration import prepare_record
    from service.store.memory import MemoryStore

    settings = common.method_settings(args, store="memory", sample_scene=False, models_dir=args.models_dir,
                                      workers=1)
    runtime = Runtime(settings, MemoryStore(), {})
    try:
        runtime.store.put(prepare_record(bench.mesh, list(runtime.methods.values()), "bench", ""))

        def ask(i: int, prior: np.ndarray | None) -> dict:
            intr = bench.frames[i].intrinsics
            return runtime.localize_sync("bench", *uploads[i], intr.fx, intr.fy, intr.cx, intr.cy, 1000.0, None, None,
                                         None if prior is None else Prior(prior))
        return _passes(bench, ask, args)
    finally:
        runtime.close()


def _over_http(args: argparse.Namespace, bench, uploads) -> tuple[dict, dict]:
    """The passes through `reloc serve` (one worker, the memory store) with reloc.client."""
    from reloc.client import Client

    env = {"RELOC_WORKERS": "1", "RELOC_STORE": "memory", "RELOC_JOBS": "inline", "RELOC_MODELS_DIR": args.models_dir,
           **common.method_env(args)}
    with common.ServerProcess(env, args.log or None) as server:
        code, seconds, body = server.register("bench", bench.mesh)
        if code not in (200, 201):
            raise SystemExit(f"registration failed: {code} {body}")
        with Client(server.url) as client:
            def ask(i: int, prior: np.ndarray | None) -> dict:
                intr = bench.frames[i].intrinsics
                r = client.localize("bench", uploads[i][0], uploads[i][1], (intr.fx, intr.fy, intr.cx, intr.cy),
                                    prior=prior)
                return {"pose": None if r.pose is None else r.pose.tolist(), "status": r.status,
                        "from_prior": r.from_prior}
            return _passes(bench, ask, args)


def _steps(poses: list) -> dict:
    """Median metres and degrees between consecutive true poses: how far a prior lags."""
    from core.geometry import rotation_error_deg

    pairs = [(a, b) for a, b in zip(poses, poses[1:], strict=False) if a is not None and b is not None]
    if not pairs:
        return {"m": float("nan"), "deg": float("nan")}
    return {"m": float(np.median([np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in pairs])),
            "deg": float(np.median([rotation_error_deg(a[:3, :3], b[:3, :3]) for a, b in pairs]))}


def _same(a: dict, b: dict) -> bool:
    if (a["pose"] is None) != (b["pose"] is None):
        return False
    return a["pose"] is None or bool(np.allclose(a["pose"], b["pose"], atol=1e-6))


def _report(figures: dict, args: argparse.Namespace) -> None:
    rows = []
    for name in ("global", "tracked", "wrong_prior"):
        f = figures[name]
        rows.append([name, f["ms"]["median"], f["ms"]["p95"], f["pose_5cm_5deg"], f["from_prior"]])
    print(f"frames {100 * figures['step']['m']:.1f} cm and {figures['step']['deg']:.1f} deg apart (median)")
    print(common.table(["pass", "median ms", "p95 ms", "Pose(5cm,5deg)", "from prior"], rows))
    fp = figures["tracked"]["ms_from_prior"]
    print(f"tracked answers from the prior: median {fp['median']:.1f} ms, p95 {fp['p95']:.1f} ms ({fp['n']} frames)")
    print(f"prior {args.wrong_m} m and {args.wrong_deg} deg off: {figures['wrong_prior']['answers_changed']} of "
          f"{figures['scene']['frames']} answers differ from the global search's")
    m = figures["machine"]
    print(f"reference loop: {m['reference_ms']:.1f} ms at the start, {m['reference_ms_at_end']:.1f} ms at the end")
