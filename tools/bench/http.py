"""`reloc bench http`: end-to-end latency and throughput over HTTP.

Starts `reloc serve` on a free loopback port for each worker count (1 worker: the memory
store; more: Redis, 127.0.0.1:6379 under a key prefix of this run or a redis-server of our
own, and one `reloc worker` that runs the registrations, idle while the clients run),
running the methods `--method`, `--methods` and `--preset` name (its RELOC_METHOD,
RELOC_METHODS and RELOC_PRESET); registers the benchmark scene through PUT /admin/scenes,
warms every worker up, then runs closed-loop clients (each sends its next frame when the
last one answered) at each concurrency: p50/p95/p99 of the client-side latency, requests per
second, errors. The load generator runs on the same machine and takes CPU from the server; on
2 cores that matters.
Baseline measured in the same run, before any server starts: the image encoder alone.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import tempfile

import numpy as np

from tools.bench import common


def add_arguments(p: argparse.ArgumentParser) -> None:
    common.add_common_arguments(p, vertices=60_000)
    p.add_argument("--concurrency", default="1,2,4,8", help="comma list of client counts")
    p.add_argument("--workers", default="1,2", help="comma list of worker-process counts")
    p.add_argument("--requests", type=int, default=60, help="timed requests per (workers, concurrency)")
    p.add_argument("--frames", type=int, default=20, help="distinct query frames to cycle through")
    p.add_argument("--rgb-only", action="store_true",
                   help="the queries carry no depth (a client without a depth sensor): the service answers them "
                        "with 'colour' (--methods views,colour); the timed runs wait for the scene's learn job")
    common.add_server_arguments(p)
    p.add_argument("--locust", type=float, default=0.0,
                   help="also run tests/load/locustfile.py this many seconds against the server with the most "
                        "workers (the acceptance run: 60)")
    p.add_argument("--locust-users", type=int, default=4, help="localising locust users (plus one re-registering)")
    p.add_argument("--locust-p95-ms", type=float, default=200.0, help="the locust run fails above this p95")
    p.add_argument("--locust-reregister-s", type=float, default=30.0, help="period of the re-registrations")
    common.add_method_arguments(p)


def run(args: argparse.Namespace) -> int:
    from methods.paper.encoders import ModelBundle

    info = common.announce_machine()
    concurrency = [int(x) for x in args.concurrency.split(",") if x.strip()]
    workers = [int(x) for x in args.workers.split(",") if x.strip()]
    path, settings, bench, frames, uploads = common.served_bench(args)
    # One worker's share of the cores, as the server's sessions get by default.
    base_threads = args.ort_threads or max(1, info["cores"] // max(workers))
    bundle = ModelBundle.load(path, threads=base_threads)
    netframes = [bundle.prepare(f.color, f.depth, f.intrinsics) for f in frames[:10]]
    encoder = common.encoder_baseline(bundle, netframes, 30)
    del bundle, netframes
    print(f"baseline image encoder alone ({base_threads} threads): median {encoder['median']:.1f} ms")
    log = common.log_path(args, "http")
    mesh_ply, semantic_ply = common.mesh_ply_bytes(bench.mesh), common.mesh_ply_bytes(bench.mesh, semantic=True)
    runs = []
    for w in workers:
        runs.extend(_run_workers(args, w, concurrency, bench, uploads, mesh_ply, semantic_ply, log))
    figures = {"machine": info, "model": os.path.basename(path), "vertices": int(len(bench.mesh.vertices)),
               "scene": bench.source, "frames": len(frames), "requests_per_level": args.requests,
               "encoder_alone_ms": encoder, "encoder_threads": base_threads, "runs": runs,
               "blas_threads": args.blas_threads or None, "method": args.method, "rgb_only": args.rgb_only,
               "methods": settings.method_names, "presets": settings.presets,
               "server_log": log}
    _report(figures)
    common.write_json(args.out, figures)
    return 0 if all(not r["errors"] for r in runs) else 1


def _run_workers(args, w: int, concurrency: list[int], bench, uploads, mesh_ply: bytes, semantic_ply: bytes,
                 log: str) -> list[dict]:
    env = common.server_env(args, w, max(concurrency))
    out = []
    with contextlib.ExitStack() as stack:
        if w > 1:
            # the deployment of several workers: Redis, and registrations queued for a `reloc worker`
            redis = stack.enter_context(common.BenchRedis(args.redis_url))
            env.update(redis.env(), RELOC_JOBS="queue")
        else:
            env.update(RELOC_STORE="memory", RELOC_JOBS="inline")
        with common.ServerProcess(env, log) as server:
            if w > 1:
                stack.enter_context(common.WorkerProcess(server.env, log_path=common.worker_log_path(log)))
            code, seconds, body = server.register("bench", bench.mesh, mesh_ply, semantic_ply, model=args.model)
            if code not in (200, 201):
                raise SystemExit(f"registration failed: {code} {body}")
            print(f"{w} worker(s) on {server.url}: scene registered over HTTP in {seconds:.1f} s")
            if args.rgb_only:
                learned = server.wait_for_method("bench", "colour")
                print(f"  'colour' answers the scene {learned:.1f} s later (its learn job)")
            # every worker loads the scene (cache miss) before the timed runs
            common.closed_loop(server.url, ["bench"], uploads, max(2, 2 * w), 4 * w)
            for c in concurrency:
                if args.requests <= 0:
                    break
                res = common.closed_loop(server.url, ["bench"], uploads, c, args.requests,
                                         progress_label=f"http workers={w} concurrency={c}")
                out.append({"workers": w, "concurrency": c, **res.figures(), "registration_http_s": seconds})
            if args.locust > 0 and w == max(int(x) for x in args.workers.split(",") if x.strip()):
                out.append(_locust(args, server, bench, mesh_ply, semantic_ply, w))
    return out


def _locust(args, server, bench, mesh_ply: bytes, semantic_ply: bytes, workers: int) -> dict:
    """tests/load/locustfile.py against this server: localisations over two scenes ('bench'
    and a copy 'bench-b', which one locust user replaces every --locust-reregister-s)."""
    import json
    import subprocess
    import sys

    code, _, body = server.register("bench-b", bench.mesh, mesh_ply, semantic_ply, model=args.model)
    if code not in (200, 201):
        raise SystemExit(f"registration of bench-b failed: {code} {body}")
    with tempfile.TemporaryDirectory(prefix="reloc-bench-locust-") as tmp:
        frames_dir, mesh_dir = os.path.join(tmp, "frames"), os.path.join(tmp, "mesh")
        os.makedirs(frames_dir)
        os.makedirs(mesh_dir)
        for i, f in enumerate(bench.frames[: args.frames]):
            rgb, depth = common.frame_bytes(f)
            with open(os.path.join(frames_dir, f"frame-{i:06d}.color.jpg"), "wb") as fh:
                fh.write(rgb)
            with open(os.path.join(frames_dir, f"frame-{i:06d}.depth.png"), "wb") as fh:
                fh.write(depth)
        k = bench.frames[0].intrinsics
        meta = {"intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height},
                "dynamic_classes": common.dynamic_classes(bench.mesh), "up": np.asarray(bench.mesh.up).tolist()}
        for folder in (frames_dir, mesh_dir):
            with open(os.path.join(folder, "scene.json"), "w") as fh:
                json.dump(meta, fh)
        with open(os.path.join(mesh_dir, "mesh.ply"), "wb") as fh:
            fh.write(mesh_ply)
        with open(os.path.join(mesh_dir, "semantic.ply"), "wb") as fh:
            fh.write(semantic_ply)
        options = ["--scenes", "bench,bench-b", "--frames", frames_dir, "--admin-token", server.admin_token,
                   "--reregister-scene", "bench-b", "--reregister-mesh", os.path.join(mesh_dir, "mesh.ply"),
                   "--reregister-s", str(args.locust_reregister_s), "--p95-ms", str(args.locust_p95_ms),
                   "--max-requests", str(int(100 * args.locust) + 100), "--max-seconds", str(args.locust + 30)]
        users = args.locust_users + 1
        print(f"locust: {args.locust_users} localising users + 1 re-registering, {args.locust:.0f} s, "
              f"{workers} workers")
        run = subprocess.run([sys.executable, "-m", "locust",
                              "-f", str(common.REPO_ROOT / "tests" / "load" / "locustfile.py"),
                              "--headless", "-u", str(users), "-r", str(users), "-t", f"{args.locust:.0f}s",
                              "--host", server.url, "--only-summary", "--stop-timeout", "30", *options],
                             capture_output=True, text=True, timeout=args.locust + 180)
    lines = [line for line in run.stdout.splitlines() if line.startswith("reloc load")]
    print("\n".join(lines) or run.stdout[-2000:] + run.stderr[-2000:])
    summary = {}
    for line in lines:
        if line.startswith("reloc load summary: "):
            summary = json.loads(line.split(": ", 1)[1])
    return {"workers": workers, "locust": summary, "locust_exit_code": run.returncode,
            "locust_users": args.locust_users, "errors": {} if run.returncode == 0 else {"locust": run.returncode}}


def _report(figures: dict) -> None:
    enc = figures["encoder_alone_ms"]["median"]
    rows = []
    for r in figures["runs"]:
        if "locust" in r:
            continue
        lat = r["latency_ms"]
        rows.append([f"{r['workers']} worker(s), c={r['concurrency']}", lat["median"], lat["p95"], lat["p99"],
                     r["server_total_ms"]["median"], r["requests_per_s"], sum(r["errors"].values()),
                     common.ratio(lat["median"], enc), r["requests_per_s"] * enc / 1000.0])
    m = figures["machine"]
    if rows:
        print(common.table(["run", "p50 ms", "p95 ms", "p99 ms", "server p50", "req/s", "errors", "p50 / encoder",
                            "req/s x encoder s"], rows,
                           title=f"HTTP end to end, {figures['vertices']}-vertex scene, "
                                 f"{figures['requests_per_level']} requests per row ({m['cores']} cores, "
                                 f"{m['cpu_model']}; clients on the same machine)"))
    print(f"baseline: image encoder alone median {enc:.1f} ms ({figures['encoder_threads']} threads); "
          "'req/s x encoder s' = throughput relative to back-to-back encoder calls in one process")
    for r in figures["runs"]:
        if "locust" in r:
            s = r["locust"]
            if s:
                print(f"acceptance locust ({r['workers']} workers, {r['locust_users']} users, {s['elapsed_s']:.0f} s): "
                      f"{s['localize_per_s']:.1f} localisations/s (>= 10), p50 {s['localize_p50_ms']} ms, "
                      f"p95 {s['localize_p95_ms']} ms, failures {s['total_failures']}, "
                      f"re-registrations {s['reregistrations']}; exit code {r['locust_exit_code']}")
            continue
        if r["workers"] == 1 and r["concurrency"] == 1:
            lat = r["latency_ms"]
            if figures.get("rgb_only"):
                print(f"acceptance c=1, colour alone: p50 {lat['median']:.0f} ms (<= 150)")
            else:
                print(f"acceptance c=1: p50 {lat['median']:.0f} ms (<= 120), p95 {lat['p95']:.0f} ms (<= 200)")
        if r["workers"] == 2 and r["concurrency"] == 4:
            print(f"acceptance 2 workers c=4: {r['requests_per_s']:.1f} localisations/s (>= 10), "
                  f"errors {sum(r['errors'].values())}")
