"""`reloc bench registration`: registration time and resident memory per scene vs vertex count.

For each size the benchmark scene is resampled (scenes/resample.py) and registered in a
fresh process, as a worker of the service does it: parse the uploaded PLY files
(`load_scene_mesh`), `prepare_scene` (normals, neighbour lists, features, the mesh encoder when
`--embeddings` and the default method ask for it, the view index, the ICP grid), then
the per-worker `PreparedScene` (ICP target). Memory is the resident-set growth of that process
while it holds the prepared scene (everything else freed), and its peak during registration.
Baseline measured in the same run on the same mesh: the FPFH baseline's per-scene preparation.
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
    p.add_argument("--sizes", default="25000,50000,100000,200000", help="comma list of vertex counts")
    p.add_argument("--repeats", type=int, default=1, help="registrations per size (median reported)")
    p.add_argument("--no-fpfh", action="store_true", help="skip the FPFH preparation baseline")
    p.add_argument("--embeddings", choices=("auto", "always"), default="auto",
                   help="the service's RELOC_EMBEDDINGS: auto (the default) runs the mesh encoder only for a method "
                        "that reads its output; always runs it for every scene")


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


def register_once(model_path: str, threads: int, mesh_path: str, semantic_path: str, dynamic: str, up: str,
                  fpfh: bool, record_path: str, embeddings: str = "auto") -> dict:
    """Runs in a fresh process: one registration as the worker that answers the PUT does it,
    its step times, the memory it leaves in that process (including what onnxruntime keeps
    from the mesh encoder run) and its peak. Writes the record to record_path (.npz)."""
    from tools.bench.solver import single_threaded_blas
    from methods.paper.encoders import ModelBundle
    from service.scene.load import load_scene_mesh
    from service.scene.registration import PreparedScene, prepare_scene
    from service.runtime import registers_embeddings
    from service.settings import Settings
    from service.store.base import COARSE_VIEW, PER_VIEW

    single_threaded_blas()
    bundle = ModelBundle.load(model_path, threads=threads)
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
    record = prepare_scene(mesh.vertices, mesh.faces, mesh.colors, mesh.semantic_colors, mesh.movable, mesh.up,
                           bundle, scene_id="bench", model_name=bundle.name, timing_ms=steps,
                           embed=registers_embeddings(Settings(embeddings=embeddings)))
    record.version = 1
    t2 = time.perf_counter()
    prepared = PreparedScene.from_record(record)
    t3, c3 = time.perf_counter(), time.process_time()
    n_vertices, n_faces = len(record.vertices), len(record.faces)
    np.savez(record_path, meta=np.array(json.dumps(record.meta())), **record.arrays())
    del mesh, mesh_bytes, semantic_bytes, record
    gc.collect()
    after = _proc_status()
    arrays = sum(a.nbytes for a in prepared.record.arrays().values())
    views = sum(getattr(prepared.record, k).nbytes for k in PER_VIEW + COARSE_VIEW)
    out = {"vertices": n_vertices, "faces": n_faces, "parse_ms": (t1 - t0) * 1000.0, "prepare_ms": (t2 - t1) * 1000.0,
           "steps_ms": steps, "worker_prepare_ms": (t3 - t2) * 1000.0, "total_ms": (t3 - t0) * 1000.0,
           "cpu_ms": (c3 - c0) * 1000.0,
           "registering_rss_held_mb": (after["VmRSS"] - before["VmRSS"]) / MiB,
           "rss_peak_mb": (after["VmHWM"] - before["VmRSS"]) / MiB, "record_arrays_mb": arrays / MiB,
           "view_index_mb": views / MiB, "views": int(len(prepared.record.view_poses)),
           # the nearest-point tables a worker holds (static surfaces, whole mesh) and their packed size in the record
           "icp_grid_mb": sum(t.grid.nbytes for t in (prepared.icp_target, prepared.full_target)
                              if t is not None and t.grid is not None) / MiB,
           "icp_grids_packed_mb": (prepared.record.icp_grid.nbytes + prepared.record.icp_grid_all.nbytes) / MiB}
    if fpfh:
        from tools.eval.fpfh import FpfhBaseline

        t = time.perf_counter()
        FpfhBaseline().prepare(prepared.icp_target)
        out["fpfh_prepare_ms"] = (time.perf_counter() - t) * 1000.0
    return out


def hold_once(model_path: str, threads: int, record_path: str) -> dict:
    """Runs in a fresh process: a serving worker (models loaded) receives the stored record
    and builds its PreparedScene; the resident growth while it holds it."""
    from methods.paper.encoders import ModelBundle
    from service.scene.registration import PreparedScene
    from service.store.base import SceneRecord

    bundle = ModelBundle.load(model_path, threads=threads)
    gc.collect()
    _reset_peak()
    before = _proc_status()
    t = time.perf_counter()
    with np.load(record_path) as z:
        meta = json.loads(str(z["meta"]))
        arrays = {k: z[k] for k in z.files if k != "meta"}
    from service.pipeline.localize import reads_embeddings
    from service.settings import Settings

    # as a serving worker with the default settings holds it
    keep = reads_embeddings(Settings().localize_method)
    prepared = PreparedScene.from_record(SceneRecord.from_parts(meta, arrays), keep_embeddings=keep)
    ms = (time.perf_counter() - t) * 1000.0
    del arrays
    gc.collect()
    after = _proc_status()
    assert prepared.static_count >= 0 and bundle is not None
    return {"worker_load_ms": ms, "rss_held_mb": (after["VmRSS"] - before["VmRSS"]) / MiB,
            "worker_rss_peak_mb": (after["VmHWM"] - before["VmRSS"]) / MiB}


def run(args: argparse.Namespace) -> int:
    import multiprocessing as mp

    from core.progress import Progress

    info = common.announce_machine()
    sizes = [int(x) for x in args.sizes.split(",") if x.strip()]
    path, n_threads = common.model_dir(args), common.threads(args)
    base = common.load_bench_scene(args.data, args.scene, 0, max_frames=1)
    ctx = mp.get_context("spawn")
    results = []
    prog = Progress(len(sizes) * args.repeats, "bench registration", every=0.0)
    with tempfile.TemporaryDirectory(prefix="reloc-bench-reg-") as tmp:
        for n in sizes:
            mesh = resample_mesh(base.mesh, n, cache_key=base.source)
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
                                                     not args.no_fpfh and r == 0, record_path, args.embeddings))
                with ctx.Pool(1, maxtasksperchild=1) as pool:
                    one.update(pool.apply(hold_once, (path, n_threads, record_path)))
                runs.append(one)
                prog.update(extra=f"{n} vertices: {runs[-1]['total_ms'] / 1000:.1f} s")
            best = sorted(runs, key=lambda x: x["total_ms"])[len(runs) // 2]
            best["fpfh_prepare_ms"] = runs[0].get("fpfh_prepare_ms")
            best["requested_vertices"] = n
            best["repeats_total_ms"] = [x["total_ms"] for x in runs]
            results.append(best)
    figures = {"machine": info, "model": os.path.basename(path), "onnx_threads": n_threads, "source": base.source,
               "embeddings": args.embeddings, "sizes": results}
    _report(figures)
    common.write_json(args.out, figures)
    return 0


def _report(figures: dict) -> None:
    rows = []
    for r in figures["sizes"]:
        s = r["steps_ms"]
        rows.append([r["vertices"], r["parse_ms"] / 1000, s.get("normals", 0) / 1000, s.get("neighbours", 0) / 1000,
                     s.get("mesh_encoder", 0) / 1000, r["worker_prepare_ms"] / 1000, r["total_ms"] / 1000,
                     r["rss_held_mb"], r["registering_rss_held_mb"], r["rss_peak_mb"], r["record_arrays_mb"],
                     common.ratio(r["total_ms"], r.get("fpfh_prepare_ms") or float("nan"))])
    m = figures["machine"]
    print(common.table(["vertices", "parse s", "normals s", "neighbours s", "encoder s", "ICP target s", "total s",
                        "worker MB", "registrar MB", "peak MB", "arrays MB", "x FPFH prep"], rows,
                       title=f"registration per scene ({m['cores']} cores, {m['cpu_model']}, "
                             f"{figures['onnx_threads']} onnxruntime threads)"))
    cores = figures["machine"]["cores"]
    print("CPU seconds of the whole registration (all threads): " + ", ".join(
        f"{r['vertices']}: {r['cpu_ms'] / 1000:.1f} s (>= {r['cpu_ms'] / 1000 / cores:.1f} s wall on {cores} idle cores)"
        for r in figures["sizes"] if "cpu_ms" in r))
    print("worker MB: resident growth of a serving worker holding the prepared scene; registrar MB: what the "
          "registering process still holds after it (memory the allocators keep); peak MB: during registration; "
          "x FPFH prep: our registration time / the FPFH baseline's per-scene preparation")
    for r in figures["sizes"]:
        if r["requested_vertices"] == 100_000:
            print(f"acceptance 100k vertices: registration {r['total_ms'] / 1000:.1f} s (<= 10), "
                  f"held {r['rss_held_mb']:.0f} MB (<= 250)")
