"""`reloc bench scenes`: many scenes in Redis, workers with a bounded scene cache.

One scene is prepared once in this process (`prepare_record` for the deployment's methods:
the same record a PUT to the served workers would store) and written to Redis under
`--scenes` ids (a key prefix of this run on 127.0.0.1:6379, or a redis-server of our own);
then `reloc serve` runs with `--workers` workers sharing that Redis, each keeping at most
`--cache` loaded scenes, and running the methods `--method`, `--methods` and `--preset` name
(RELOC_METHOD, RELOC_METHODS, RELOC_PRESET). Phases:
- hit: requests spread over as many scenes as the cache holds, after every worker has them
  (`common.warm`);
- miss: requests cycle over all scenes in order, from the first one not cached, so the LRU
  never holds the next one (fetch from Redis + deserialise + ICP target per request);
- spread: requests uniformly at random over all scenes at the given concurrency.
Baseline measured in the same run: the image encoder alone.
"""
from __future__ import annotations

import argparse
import dataclasses
import os

import numpy as np

from tools.bench import common


def add_arguments(p: argparse.ArgumentParser) -> None:
    common.add_common_arguments(p, vertices=60_000)
    p.add_argument("--scenes", type=int, default=50, help="registered scenes")
    p.add_argument("--cache", type=int, default=4, help="RELOC_CACHE_SCENES: loaded scenes per worker")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--requests", type=int, default=50, help="timed requests per phase")
    p.add_argument("--concurrency", type=int, default=2, help="clients of the spread phase")
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--redis-url", help="Redis to use (default: 127.0.0.1:6379 under a prefix, or our own)")
    p.add_argument("--log", help="server log file (default: a temporary file)")
    common.add_method_arguments(p)


def run(args: argparse.Namespace) -> int:
    import methods as registry
    from core.progress import Progress
    from methods.base import Resources
    from methods.paper.encoders import ModelBundle
    from service.scene.registration import prepare_record
    from tools.bench.solver import single_threaded_blas

    single_threaded_blas()
    info = common.announce_machine()
    if args.cache >= args.scenes:
        raise SystemExit("--cache must be smaller than --scenes, or nothing ever misses")
    path = common.model_dir(args)
    settings = common.method_settings(args)
    bench = common.load_bench_scene(args.data, args.scene, args.vertices, max_frames=args.frames)
    frames = bench.frames[: args.frames]
    uploads = [(*common.frame_bytes(f), common.localize_form(f)) for f in frames]
    threads = max(1, info["cores"] // args.workers)
    bundle = ModelBundle.load(path, threads=threads)
    netframes = [bundle.prepare(f.color, f.depth, f.intrinsics) for f in frames[:10]]
    encoder = common.encoder_baseline(bundle, netframes, 30)
    mesh = bench.mesh
    # the record a PUT to the served workers would store: the artifacts of the methods they run
    resources = Resources({bundle.name: bundle}, bundle.name)
    deployment = [registry.build(name, settings.presets, resources) for name in settings.method_names]
    record = prepare_record(mesh, deployment, "bench-00", bundle.name)
    del bundle, netframes, deployment, resources
    ids = [f"bench-{i:02d}" for i in range(args.scenes)]
    record_mb = sum(a.nbytes for a in record.arrays().values()) / 2**20
    artifacts_mb = {name: art.nbytes / 2**20 for name, art in record.artifacts.items()}
    print(f"scene: {bench.source} -> {len(mesh.vertices)} vertices, {record_mb:.0f} MB of arrays per record ("
          + ", ".join(f"{name} {mb:.0f} MB" for name, mb in artifacts_mb.items())
          + f"); {args.scenes} scenes, {args.workers} workers x cache {args.cache}; methods "
          f"{', '.join(settings.method_names)} (presets: {common.presets_line(settings)})")
    log = common.log_path(args, "scenes")
    with common.BenchRedis(args.redis_url) as redis:
        store = redis.store()
        prog = Progress(len(ids), "writing scenes to Redis")
        for scene_id in ids:
            store.put(dataclasses.replace(record, scene_id=scene_id, version=0))
            prog.update()
        store.close()
        env = {"RELOC_WORKERS": str(args.workers), **redis.env(), "RELOC_CACHE_SCENES": str(args.cache),
               "RELOC_MODELS_DIR": args.models_dir, "RELOC_QUEUE_SIZE": str(max(8, args.concurrency)),
               **common.method_env(args)}
        with common.ServerProcess(env, log) as server:
            hot = ids[: args.cache]
            warm_passes = common.warm(server.url, hot, uploads, args.workers)
            phases = {
                "hit": common.closed_loop(server.url, hot, uploads, 1, args.requests, "phase hit", seed=1),
                # from the first scene not cached: the hot ones come last, evicted by then
                "miss": common.closed_loop(server.url, ids[args.cache:] + hot, uploads, 1, args.requests,
                                           "phase miss", pick="cycle"),
                "spread": common.closed_loop(server.url, ids, uploads, args.concurrency, args.requests,
                                             "phase spread", seed=2),
            }
    figures = {"machine": info, "model": os.path.basename(path), "vertices": int(len(mesh.vertices)),
               "warm_passes": warm_passes,
               "scenes": args.scenes, "workers": args.workers, "cache_per_worker": args.cache,
               "record_arrays_mb": record_mb, "methods": settings.method_names, "presets": settings.presets,
               "record_artifacts_mb": artifacts_mb, "encoder_alone_ms": encoder,
               "server_log": log, "phases": {}}
    for name, res in phases.items():
        scene_ms = [float(t.get("scene", np.nan)) for t in res.server_timing]
        figures["phases"][name] = {**res.figures(), "server_scene_ms": common.summarise(scene_ms),
                                   "cache_misses": sum(map(common.missed, res.server_timing)),
                                   "concurrency": args.concurrency if name == "spread" else 1}
    _report(figures)
    common.write_json(args.out, figures)
    return 0 if all(not p["errors"] for p in figures["phases"].values()) else 1


def _report(figures: dict) -> None:
    enc = figures["encoder_alone_ms"]["median"]
    rows = []
    for name, p in figures["phases"].items():
        lat = p["latency_ms"]
        rows.append([f"{name} (c={p['concurrency']})", lat["median"], lat["p95"], p["server_scene_ms"]["median"],
                     p["server_scene_ms"]["p95"], p["requests_per_s"], sum(p["errors"].values()),
                     p["cache_misses"], common.ratio(lat["median"], enc)])
    m = figures["machine"]
    print(common.table(["phase", "p50 ms", "p95 ms", "scene p50 ms", "scene p95 ms", "req/s", "errors",
                        "cache misses", "p50 / encoder"], rows,
                       title=f"{figures['scenes']} scenes of {figures['vertices']} vertices in Redis, "
                             f"{figures['workers']} workers x cache {figures['cache_per_worker']} "
                             f"({m['cores']} cores, {m['cpu_model']})"))
    hit, miss = figures["phases"]["hit"], figures["phases"]["miss"]
    print(f"cache miss costs {miss['latency_ms']['median'] - hit['latency_ms']['median']:.0f} ms at the median "
          f"(server scene lookup {hit['server_scene_ms']['median']:.1f} ms on hit, "
          f"{miss['server_scene_ms']['median']:.1f} ms on miss); baseline image encoder alone {enc:.1f} ms")
