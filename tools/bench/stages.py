"""`reloc bench stages`: where the time of one localisation goes, stage by stage.

The scene is registered in process for the methods the flags name (`--method`, `--methods`,
`--preset`, as RELOC_METHOD, RELOC_METHODS and RELOC_PRESET choose them for the service), then
each frame goes through the worker's own path without HTTP (`Runtime.localize_sync`: scene cache, decode of the uploaded
JPEG + 16-bit PNG, then the method's stages: for 'views' (the default) query thumbnail, view
retrieval, batched ICP from the candidate views, full ICP and confidence; for 'paper'
preprocess, image encoder, routing, back-projection, RANSAC, ICP, confidence) and the response
model's JSON serialisation. Routing is split per level by timing the routing module's own
level functions (level 0 = in-image classifier over all vertices, levels 1..6 = descent +
confidence head, offset head). Baselines measured in the same run: the image encoder alone,
and the FPFH baseline of tools/eval.
"""
from __future__ import annotations

import argparse
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from tools.bench import common

STAGE_ORDER = ("scene", "decode", "preprocess", "encode", "route", "correspond", "solve_pose", "refine_icp",
               "thumbnail", "retrieve", "verify", "refine", "confidence", "serialise")
STAGE_LABELS = {"scene": "scene lookup (cache)", "decode": "decode (JPEG + PNG)", "preprocess": "resize / preprocess",
                "thumbnail": "query thumbnail (resample)", "retrieve": "view retrieval",
                "verify": "batched ICP from candidate poses", "refine": "full ICP + photometric check",
                "encode": "image encoder", "route": "routing (all levels)", "correspond": "back-projection",
                "solve_pose": "RANSAC + Kabsch", "refine_icp": "ICP", "confidence": "confidence",
                "serialise": "serialisation (JSON)"}
# Stages that are neither the method's network nor its search for the pose (routing, retrieval,
# RANSAC, ICP): what a request costs around the work it exists for. The runtime and the
# methods time the first five; this bench times the serialisation itself (`_time_stages`).
OVERHEAD_STAGES = ("scene", "decode", "preprocess", "thumbnail", "confidence")


def add_arguments(p: argparse.ArgumentParser) -> None:
    common.add_common_arguments(p, vertices=60_000)
    p.add_argument("--frames", type=int, default=60,
                   help="timed localisations (frames cycle; at least 50 for the report)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--fpfh-runs", type=int, default=5, help="frames for the FPFH baseline (0 = skip it)")
    p.add_argument("--profile", help="also write a cProfile of the timed localisations here (.pstats)")
    p.add_argument("--route-chunk", type=int,
                   help="RoutingConfig.chunk of the paper method's routing for this run "
                        "(default: the routing default)")
    common.add_method_arguments(p)


class RoutingTimer:
    """Per-level wall time inside `route`, by wrapping the routing module's level functions."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = defaultdict(float)

    def reset(self) -> None:
        self.ms = defaultdict(float)

    @contextmanager
    def installed(self, bundle) -> Iterator[RoutingTimer]:
        from methods.paper import routing

        originals = {name: getattr(routing, name) for name in ("in_image_probability", "_descend", "_brute_force")}
        heads = bundle.heads
        conf, offset = heads.confidence, heads.offset
        timer = self

        def timed(key_of, fn):
            def wrapper(*a, **kw):
                t = time.perf_counter()
                try:
                    return fn(*a, **kw)
                finally:
                    key = key_of(*a, **kw)
                    if key:
                        timer.ms[key] += (time.perf_counter() - t) * 1000.0
            return wrapper

        routing.in_image_probability = timed(lambda *_args, **_kwargs: "level0", originals["in_image_probability"])
        routing._descend = timed(lambda _e, _f, _hv, _hc, level, _k: f"level{level}", originals["_descend"])
        routing._brute_force = timed(lambda *_args, **_kwargs: "brute_force", originals["_brute_force"])
        # level 0's head runs inside in_image_probability, already counted there
        heads.confidence = timed(lambda level, *_args, **_kwargs: f"level{level}" if level else None, conf)
        heads.offset = timed(lambda *_args, **_kwargs: "offset", offset)
        try:
            yield self
        finally:
            for name, fn in originals.items():
                setattr(routing, name, fn)
            del heads.confidence, heads.offset  # back to the class methods


def route_overrides(names: list[str], chunk: int | None) -> dict[str, dict]:
    """Runtime overrides that set RoutingConfig.chunk in every method of `names` that routes."""
    if not chunk:
        return {}
    routing = {"routing": {"chunk": int(chunk)}}
    out: dict[str, dict] = {}
    if "paper" in names:
        out["paper"] = routing
    return out


def _runtime(bundle, args: argparse.Namespace):
    from service.runtime import Runtime
    from service.store.memory import MemoryStore

    settings = common.method_settings(args, store="memory", sample_scene=False, models_dir=args.models_dir, workers=1)
    overrides = route_overrides(settings.method_names, args.route_chunk)
    return Runtime(settings, MemoryStore(), {bundle.name: bundle}, overrides=overrides)


def run(args: argparse.Namespace) -> int:
    from core.icp import IcpTarget
    from core.progress import Progress
    from methods.paper.encoders import ModelBundle
    from service.scene.registration import prepare_record
    from service.schemas import LocalizeResult
    from tools.bench.solver import single_threaded_blas

    single_threaded_blas()
    info = common.announce_machine()
    n_threads = common.threads(args)
    bundle = ModelBundle.load(common.model_dir(args), threads=n_threads)
    bench = common.load_bench_scene(args.data, args.scene, args.vertices)
    mesh = bench.mesh
    print(f"scene: {bench.source} -> {len(mesh.vertices)} vertices, {len(mesh.faces)} faces; "
          f"{len(bench.frames)} query frames {bench.frames[0].color.shape[1]}x{bench.frames[0].color.shape[0]}; "
          f"model {bundle.name} ({n_threads} onnxruntime threads, level-0 classifier in "
          f"{'ONNX (in_image.onnx)' if bundle._in_image is not None else 'numpy (no in_image.onnx)'})")
    runtime = _runtime(bundle, args)
    presets = runtime.settings.presets
    print(f"method {args.method}; methods {', '.join(runtime.methods)} "
          f"(presets: {common.presets_line(runtime.settings)})")
    try:
        record = prepare_record(mesh, list(runtime.methods.values()), "bench", bundle.name)
        runtime.store.put(record)
        uploads = [common.frame_bytes(f) for f in bench.frames]
        figures = _time_stages(args, runtime, bench, uploads, LocalizeResult, Progress)
        netframes = [bundle.prepare(f.color, f.depth, f.intrinsics) for f in bench.frames[:10]]
        encoder = common.encoder_baseline(bundle, netframes, max(args.frames, 10))
        scene = runtime.cache.get("bench")[0]
        # the static surfaces' ICP target the method built (every method here builds it)
        target = scene.shared("icp:static", lambda: IcpTarget.from_mesh(scene.mesh.vertices, scene.mesh.faces,
                                                                        scene.mesh.static))
        fpfh = common.fpfh_baseline(target, bench.frames, args.fpfh_runs) if args.fpfh_runs > 0 else None
    finally:
        runtime.close()
    figures.update(machine=info, scene={"source": bench.source, "vertices": int(len(mesh.vertices)),
                                        "faces": int(len(mesh.faces)), "frames": len(bench.frames),
                                        "frame_size": [int(bench.frames[0].color.shape[1]),
                                                       int(bench.frames[0].color.shape[0])]},
                   model=bundle.name, onnx_threads=n_threads, encoder_alone_ms=encoder, fpfh_ms=fpfh,
                   in_image_onnx=bundle._in_image is not None, route_chunk=args.route_chunk, method=args.method,
                   presets=presets)
    _report(figures)
    common.write_json(args.out, figures)
    return 0


def _time_stages(args, runtime, bench, uploads, result_model, progress_cls) -> dict:
    timer = RoutingTimer()
    samples: dict[str, list[float]] = defaultdict(list)
    statuses: dict[str, int] = defaultdict(int)
    total, cpu, overhead, profile = [], [], [], None
    if args.profile:
        import cProfile

        profile = cProfile.Profile()
    prog = progress_cls(args.warmup + args.frames, "bench stages")
    with timer.installed(runtime.bundles[next(iter(runtime.bundles))]):
        for i in range(args.warmup + args.frames):
            k = i % len(bench.frames)
            f, (rgb, depth) = bench.frames[k], uploads[k]
            intr = f.intrinsics
            timer.reset()
            if profile is not None and i >= args.warmup:
                profile.enable()
            t, c = time.perf_counter(), time.process_time()
            result = runtime.localize_sync("bench", rgb, depth, intr.fx, intr.fy, intr.cx, intr.cy, 1000.0)
            t1 = time.perf_counter()
            result_model(**result, request_id=None).model_dump_json()
            t2, c2 = time.perf_counter(), time.process_time()
            if profile is not None:
                profile.disable()
            prog.update()
            if i < args.warmup:
                continue
            for stage, ms in result["timing_ms"].items():
                if stage != "total":
                    samples[stage].append(float(ms))
            serialise_ms = (t2 - t1) * 1000.0
            overhead.append(serialise_ms + sum(float(result["timing_ms"].get(s, 0.0)) for s in OVERHEAD_STAGES))
            for key, ms in timer.ms.items():
                samples[f"route.{key}"].append(ms)
            samples["serialise"].append(serialise_ms)
            total.append((t2 - t) * 1000.0)
            cpu.append((c2 - c) * 1000.0)
            statuses[result["status"]] += 1
    if profile is not None:
        profile.dump_stats(args.profile)
        print(f"cProfile written to {args.profile} (python -m pstats {args.profile})")
    stages = {name: common.summarise(v) for name, v in samples.items()}
    encode = np.asarray(samples.get("encode", np.zeros(len(total))))  # 'views' runs no image encoder
    share = encode / np.asarray(total) if len(encode) == len(total) else np.zeros(0)
    cpu_ms = common.summarise(cpu)
    cores = common.machine_info()["cores"]
    return {"frames": args.frames, "stages_ms": stages, "total_ms": common.summarise(total), "cpu_ms": cpu_ms,
            "cpu_bound_localisations_per_s": cores * 1000.0 / cpu_ms["median"] if cpu_ms["n"] else float("nan"),
            "statuses": dict(statuses), "encoder_share_median": float(np.median(share)) if len(share) else float("nan"),
            "encoder_share_of_medians": common.ratio(float(np.median(encode)), float(np.median(total))),
            "overhead_ms": common.summarise(overhead),
            "overhead_share_median": (float(np.median(np.asarray(overhead) / np.asarray(total))) if total
                                      else float("nan"))}


def _stage_rows(figures: dict) -> list[list]:
    stages, enc = figures["stages_ms"], figures["encoder_alone_ms"]["median"]
    total = figures["total_ms"]["median"]
    rows = []

    def row(label: str, s: dict) -> list:
        return [label, s["median"], s["p95"], s["n"], 100.0 * common.ratio(s["median"], total),
                common.ratio(s["median"], enc)]

    for name in STAGE_ORDER:
        if name in stages:
            rows.append(row(STAGE_LABELS[name], stages[name]))
        if name == "route":
            levels = sorted((k for k in stages if k.startswith("route.")), key=_level_key)
            for k in levels:
                rows.append(row("  " + k.split(".", 1)[1], stages[k]))
    rows.append(row("one localisation (total)", figures["total_ms"]))
    return rows


def _level_key(name: str) -> tuple[int, str]:
    tail = name.split(".", 1)[1]
    return (int(tail[5:]), "") if tail.startswith("level") else (99, tail)


def _report(figures: dict) -> None:
    print(common.table(["stage", "median ms", "p95 ms", "n", "% of total", "x encoder alone"], _stage_rows(figures),
                       title=f"per-stage latency over {figures['frames']} localisations "
                             f"({figures['machine']['cores']} cores, {figures['machine']['cpu_model']})"))
    enc = figures["encoder_alone_ms"]
    print(f"baseline image encoder alone: median {enc['median']:.1f} ms, p95 {enc['p95']:.1f} ms")
    if figures.get("fpfh_ms"):
        fp = figures["fpfh_ms"]
        print(f"baseline FPFH (tools/eval/fpfh.py): median {fp['median']:.1f} ms over {fp['n']} frames "
              f"(x{common.ratio(figures['total_ms']['median'], fp['median']):.2f} ours / FPFH)")
    print(f"image-encoder share of one localisation: {100 * figures['encoder_share_of_medians']:.0f}% of the median "
          f"(median per-frame share {100 * figures['encoder_share_median']:.0f}%; target >= 40%)"
          + ("; method 'views' runs no image encoder" if figures.get("method") == "views" else ""))
    over = figures["overhead_ms"]
    print(f"overhead ({', '.join(STAGE_LABELS[s] for s in OVERHEAD_STAGES + ('serialise',))}): "
          f"median {over['median']:.1f} ms, "
          f"{100 * figures['overhead_share_median']:.0f}% of a localisation (median per-frame share); the rest is the "
          "method's network and its search for the pose")
    cpu = figures["cpu_ms"]
    print(f"CPU time of one localisation (all threads of this process): median {cpu['median']:.1f} ms -> at most "
          f"{figures['cpu_bound_localisations_per_s']:.1f} localisations/s on {figures['machine']['cores']} idle cores "
          "(a load-independent bound; wall times above include waiting for the CPU)")
    print("statuses: " + ", ".join(f"{k} {v}" for k, v in sorted(figures["statuses"].items()))
          + "  (failed frames skip ICP, which lowers the totals)")
