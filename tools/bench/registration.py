"""`reloc bench registration`: registration time and resident memory per scene vs vertex count.

For each size the benchmark scene is resampled (scenes/resample.py) and registered in a
fresh process, as a worker of the service does it: parse the uploaded PLY files
(`load_scene_mesh`), `prepare_record` (normals, then each method's artifacts: for 'views' the
view index and the ICP grids, for 'paper' neighbour lists, features, the mesh encoder and the
ICP grid), then the per-worker `load_record` (ICP targets). The methods are the deployment's
(`--method`, `--methods`, `--preset`, as RELOC_METHOD, RELOC_METHODS and RELOC_PRESET choose
them for the service). Memory is the resident-set growth of that process while it holds the
loaded scene (everything else freed), and its peak during registration. Baseline measured in
the same run on the same mesh: the FPFH baseline's per-scene preparation.
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import tempfile
import time

import numpy as np

from scenes.resample import resample_mesh
from tools.bench import common

MiB = 1024 * 1024


def add_arguments(p: argparse.ArgumentParser) -> None:
    common.add_common_arguments(p, vertices=None)
    p.add_argument("--sizes", default="25000,50000,100000,200000",
                   help="comma list of vertex counts (0: the scene's mesh as it is)")
    p.add_argument("--repeats", type=int, default=1, help="registrations per size (median reported)")
    p.add_argument("--no-fpfh", action="store_true", help="skip the FPFH preparation baseline")
    common.add_method_arguments(p)


def _proc_status() -> dict[str, int]:
    """VmRSS and VmHWM (peak) of this process, bytes."""
    out = {}
    with open("/proc/self/status") as fh:
        for line in fh:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(value.split()[0]) * 1024
    return out


def _reset_peak() -> None:
    # Writing 5 to clear_refs resets VmHWM to the current RSS (Linux >= 4.0).
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def _deployment(method: str, methods: str, preset: str, model_path: str, threads: int) -> list:
    """The methods a worker of this deployment runs, each after what it requires, built with
    the model at model_path."""
    import methods as registry
    from methods.base import Resources
    from methods.paper.encoders import ModelBundle
    from service.settings import Settings

    settings = Settings(method=method, methods=methods, preset=preset)
    bundle = ModelBundle.load(model_path, threads=threads)
    resources = Resources({bundle.name: bundle}, bundle.name)
    return [registry.build(name, settings.presets, resources) for name in settings.method_names]


def _static_target(scene):
    """The static surfaces' ICP target the methods built for the scene (built here when none did)."""
    from core.icp import IcpTarget

    mesh = scene.mesh
    return scene.shared("icp:static", lambda: IcpTarget.from_mesh(mesh.vertices, mesh.faces, mesh.static))


def register_once(model_path: str, threads: int, mesh_path: str, semantic_path: str, dynamic: str, up: str,
                  fpfh: bool, record_path: str, method: str = "views", methods: str = "", preset: str = "") -> dict:
    """Runs in a fresh process: one registration as the worker that answers the PUT does it,
    its step times, the memory it leaves in that process (including what onnxruntime keeps
    from the mesh encoder run) and its peak. Writes the record to record_path (.npz)."""
    from service.scene.load import load_scene_mesh
    from service.scene.registration import load_record, prepare_record
    from tools.bench.solver import single_threaded_blas

    single_threaded_blas()
    deployment = _deployment(method, methods, preset, model_path, threads)
    model = deployment[0].resources.default_model
    with open(mesh_path, "rb") as fh:
        mesh_bytes = fh.read()
    with open(semantic_path, "rb") as fh:
        semantic_bytes = fh.read()
    gc.collect()
    _reset_peak()
    before = _proc_status()
    t0, c0 = time.perf_counter(), time.process_time()
    mesh = load_scene_mesh(mesh_bytes, "mesh.ply", semantic_bytes, "semantic.ply", dynamic, up, 10_000_000)
    t1 = time.perf_counter()
    steps: dict[str, float] = {}
    record = prepare_record(mesh, deployment, "bench", model, timing_ms=steps)
    record.version = 1
    t2 = time.perf_counter()
    scene = load_record(record, deployment)
    t3, c3 = time.perf_counter(), time.process_time()
    n_vertices, n_faces = len(record.mesh.vertices), len(record.mesh.faces)
    np.savez(record_path, meta=np.array(json.dumps(record.meta())), **record.arrays())
    arrays = sum(a.nbytes for a in record.arrays().values())
    per_method = {name: art.nbytes / MiB for name, art in record.artifacts.items()}
    packed = sum(a.nbytes for art in record.artifacts.values() for k, a in art.arrays.items()
                 if k.startswith("icp_grid"))
    views = record.artifacts.get("views")
    view_bytes = 0 if views is None else sum(a.nbytes for k, a in views.arrays.items() if not k.startswith("icp_grid"))
    n_views = 0 if views is None else int(views.meta.get("views", 0))
    del mesh, mesh_bytes, semantic_bytes, record
    gc.collect()
    after = _proc_status()
    # the nearest-point tables the worker holds (static surfaces, whole mesh), unpacked
    held = [getattr(state, key, None) for state in scene.states.values() for key in ("target", "full_target")]
    targets = {id(t): t for t in held if t is not None}   # methods share the static target
    out = {"vertices": n_vertices, "faces": n_faces, "parse_ms": (t1 - t0) * 1000.0, "prepare_ms": (t2 - t1) * 1000.0,
           "steps_ms": steps, "worker_prepare_ms": (t3 - t2) * 1000.0, "total_ms": (t3 - t0) * 1000.0,
           "cpu_ms": (c3 - c0) * 1000.0,
           "registering_rss_held_mb": (after["VmRSS"] - before["VmRSS"]) / MiB,
           "rss_peak_mb": (after["VmHWM"] - before["VmRSS"]) / MiB, "record_arrays_mb": arrays / MiB,
           "artifacts_mb": per_method, "view_index_mb": view_bytes / MiB, "views": n_views,
           "icp_grid_mb": sum(t.grid.nbytes for t in targets.values() if t.grid is not None) / MiB,
           "icp_grids_packed_mb": packed / MiB}
    if fpfh:
        from tools.eval.fpfh import FpfhBaseline

        target = _static_target(scene)
        t = time.perf_counter()
        FpfhBaseline().prepare(target)
        out["fpfh_prepare_ms"] = (time.perf_counter() - t) * 1000.0
    return out


def hold_once(model_path: str, threads: int, record_path: str, method: str = "views", methods: str = "",
              preset: str = "") -> dict:
    """Runs in a fresh process: a serving worker of the deployment (models loaded) receives
    the stored record and loads it; the resident growth while it holds it."""
    from service.scene.registration import load_record
    from service.store.base import SceneRecord

    deployment = _deployment(method, methods, preset, model_path, threads)
    gc.collect()
    _reset_peak()
    before = _proc_status()
    t = time.perf_counter()
    with np.load(record_path) as z:
        meta = json.loads(str(z["meta"]))
        arrays = {k: z[k] for k in z.files if k != "meta"}
    scene = load_record(SceneRecord.from_parts(meta, arrays), deployment)
    ms = (time.perf_counter() - t) * 1000.0
    del arrays
    gc.collect()
    after = _proc_status()
    assert set(scene.states) == {m.name for m in deployment}, f"the worker loaded only {sorted(scene.states)}"
    return {"worker_load_ms": ms, "rss_held_mb": (after["VmRSS"] - before["VmRSS"]) / MiB,
            "worker_rss_peak_mb": (after["VmHWM"] - before["VmRSS"]) / MiB}


def run(args: argparse.Namespace) -> int:
    import multiprocessing as mp

    from core.progress import Progress

    info = common.announce_machine()
    sizes = [int(x) for x in args.sizes.split(",") if x.strip()]
    path, n_threads = common.model_dir(args), common.threads(args)
    settings = common.method_settings(args)
    deployment = (args.method, args.methods, args.preset)
    print(f"methods: {', '.join(settings.method_names)} (presets: {common.presets_line(settings)})")
    base = common.load_bench_scene(args.data, args.scene, 0, max_frames=1)
    ctx = mp.get_context("spawn")
    results = []
    prog = Progress(len(sizes) * args.repeats, "bench registration", every=0.0)
    with tempfile.TemporaryDirectory(prefix="reloc-bench-reg-") as tmp:
        for n in sizes:
            mesh = base.mesh if n == 0 else resample_mesh(base.mesh, n, cache_key=base.source)
            mesh_path, sem_path = os.path.join(tmp, f"{n}.ply"), os.path.join(tmp, f"{n}.semantic.ply")
            with open(mesh_path, "wb") as fh:
                fh.write(common.mesh_ply_bytes(mesh))
            with open(sem_path, "wb") as fh:
                fh.write(common.mesh_ply_bytes(mesh, semantic=True))
            runs = []
            for r in range(args.repeats):
                record_path = os.path.join(tmp, f"{n}.record.npz")
                with ctx.Pool(1, maxtasksperchild=1) as pool:
                    one = pool.apply(register_once, (path, n_threads, mesh_path, sem_path,
                                                     json.dumps(common.dynamic_classes(mesh)),
                                                     json.dumps(np.asarray(mesh.up).tolist()),
                                                     not args.no_fpfh and r == 0, record_path, *deployment))
                with ctx.Pool(1, maxtasksperchild=1) as pool:
                    one.update(pool.apply(hold_once, (path, n_threads, record_path, *deployment)))
                runs.append(one)
                prog.update(extra=f"{n} vertices: {runs[-1]['total_ms'] / 1000:.1f} s")
            best = sorted(runs, key=lambda x: x["total_ms"])[len(runs) // 2]
            best["fpfh_prepare_ms"] = runs[0].get("fpfh_prepare_ms")
            best["requested_vertices"] = n
            best["repeats_total_ms"] = [x["total_ms"] for x in runs]
            results.append(best)
    figures = {"machine": info, "model": os.path.basename(path), "onnx_threads": n_threads, "source": base.source,
               "methods": settings.method_names, "presets": settings.presets, "sizes": results}
    _report(figures)
    common.write_json(args.out, figures)
    return 0


def _report(figures: dict) -> None:
    rows = []
    for r in figures["sizes"]:
        s = r["steps_ms"]
        rows.append([r["vertices"], r["parse_ms"] / 1000, s.get("normals", 0) / 1000, s.get("views", 0) / 1000,
                     s.get("neighbours", 0) / 1000, s.get("mesh_encoder", 0) / 1000, r["worker_prepare_ms"] / 1000,
                     r["total_ms"] / 1000, r["rss_held_mb"], r["registering_rss_held_mb"], r["rss_peak_mb"],
                     r["record_arrays_mb"],
                     common.ratio(r["total_ms"], r.get("fpfh_prepare_ms") or float("nan"))])
    m = figures["machine"]
    print(common.table(["vertices", "parse s", "normals s", "view index s", "neighbours s", "encoder s",
                        "worker load s", "total s", "worker MB", "registrar MB", "peak MB", "arrays MB",
                        "x FPFH prep"], rows,
                       title=f"registration per scene ({m['cores']} cores, {m['cpu_model']}, "
                             f"{figures['onnx_threads']} onnxruntime threads)"))
    cores = figures["machine"]["cores"]
    print("CPU seconds of the whole registration (all threads): " + ", ".join(
        f"{r['vertices']}: {r['cpu_ms'] / 1000:.1f} s "
        f"(>= {r['cpu_ms'] / 1000 / cores:.1f} s wall on {cores} idle cores)"
        for r in figures["sizes"] if "cpu_ms" in r))
    print("MB of arrays in the record, per method: " + "; ".join(
        f"{r['vertices']} vertices: " + ", ".join(f"{k} {v:.1f}" for k, v in r["artifacts_mb"].items())
        for r in figures["sizes"]))
    print("worker MB: resident growth of a serving worker holding the loaded scene; registrar MB: what the "
          "registering process still holds after it (memory the allocators keep); peak MB: during registration; "
          "x FPFH prep: our registration time / the FPFH baseline's per-scene preparation")
    for r in figures["sizes"]:
        if r["requested_vertices"] == 100_000:
            print(f"acceptance 100k vertices: registration {r['total_ms'] / 1000:.1f} s (<= 10), "
                  f"held {r['rss_held_mb']:.0f} MB (<= 250)")
