"""`reloc bench quantize`: would int8 networks pay? Speed and fidelity of quantised encoders.

onnxruntime's own quantiser makes, in a temporary folder (nothing under models/ changes):
- the image encoder in int8 QDQ form (static: activation ranges calibrated on frames of a
  scene other than the timed one; uint8 activations, per-channel int8 weights; Conv and
  MatMul), as onnxruntime recommends for convolutional networks on x86;
- the mesh encoder with dynamic int8 MatMul/Gemm weights (its graph attention is mostly
  gathers and softmax, which int8 does not touch).
Each is timed against the float32 file in the same run, interleaved (run A, run B, A, B), and
compared on outputs: the relative error of each level's embeddings, and the overlap of the
vertex set that routing's level 0 keeps (`routing.level0_keep`) when both encoders are int8.
Needs the `onnx` package (the dev extra); the service itself never imports it.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from tools.bench import common


def add_arguments(p: argparse.ArgumentParser) -> None:
    common.add_common_arguments(p, vertices=100_000)
    p.add_argument("--calib-scene", help="scene whose frames calibrate the int8 image encoder (default: another "
                                         "scene of the dataset; the timed scene's other frames when it has one scene)")
    p.add_argument("--calib-frames", type=int, default=24)
    p.add_argument("--frames", type=int, default=20, help="frames for the image encoder's timing and errors")
    p.add_argument("--runs", type=int, default=3, help="interleaved timing rounds (frames x runs image-encoder calls; "
                                                       "runs mesh-encoder calls)")


def run(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="reloc-quantize-") as tmp:
        return _run(args, tmp)


def _run(args: argparse.Namespace, tmp: str) -> int:
    import onnxruntime as ort
    from onnxruntime.quantization import (
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quantize_dynamic,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from core.mesh import vertex_normals
    from core.progress import Progress
    from methods.paper.encoders import ModelBundle, _session
    from methods.paper.features import neighbour_lists, normalisation, vertex_features
    from methods.paper.routing import RoutingConfig, level0_keep

    info = common.announce_machine()
    path = common.model_dir(args)
    threads = common.threads(args)
    bundle = ModelBundle.load(path, threads=threads)
    bench = common.load_bench_scene(args.data, args.scene, args.vertices, max_frames=args.frames + args.calib_frames)
    ds, _ = common.open_bench_dataset(args.data)
    scene = args.scene or ds.sequences()[0].scene
    others = sorted({s.scene for s in ds.sequences()} - {scene})
    calib_scene = args.calib_scene or (others[0] if others else None)
    if calib_scene:
        calib_frames = common.load_bench_scene(args.data, calib_scene, 0, max_frames=args.calib_frames).frames
        test_frames = bench.frames[: args.frames]
    else:   # one scene: calibrate on some of its frames, measure on the others
        calib_frames, test_frames = bench.frames[1::2][: args.calib_frames], bench.frames[0::2][: args.frames]
    calib = [bundle.prepare(f.color, f.depth, f.intrinsics).rgbd for f in calib_frames]
    test = [bundle.prepare(f.color, f.depth, f.intrinsics).rgbd for f in test_frames]
    print(f"image encoder: calibrated on {len(calib)} frames of {calib_scene or scene}, measured on {len(test)} "
          f"frames of {scene}; mesh encoder on {bench.source} -> {len(bench.mesh.vertices)} vertices; "
          f"{threads} onnxruntime threads")

    class Frames(CalibrationDataReader):
        def __init__(self) -> None:
            self._it = iter({"rgbd": x} for x in calib)

        def get_next(self):
            return next(self._it, None)

    image_fp32, mesh_fp32 = os.path.join(path, "image_encoder.onnx"), os.path.join(path, "mesh_encoder.onnx")
    image_pre, mesh_pre = os.path.join(tmp, "image_pre.onnx"), os.path.join(tmp, "mesh_pre.onnx")
    image_int8, mesh_int8 = os.path.join(tmp, "image_int8.onnx"), os.path.join(tmp, "mesh_int8.onnx")
    t = time.perf_counter()
    quant_pre_process(image_fp32, image_pre, skip_symbolic_shape=True)
    quantize_static(image_pre, image_int8, Frames(), quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8, per_channel=True, op_types_to_quantize=["Conv", "MatMul"])
    quant_pre_process(mesh_fp32, mesh_pre, skip_symbolic_shape=True)
    quantize_dynamic(mesh_pre, mesh_int8, weight_type=QuantType.QInt8, per_channel=True,
                     op_types_to_quantize=["MatMul", "Gemm"])
    print(f"quantised both encoders in {time.perf_counter() - t:.1f} s")

    # ---- image encoder: interleaved timing, per-level error
    sessions = {"fp32": _session(image_fp32, threads), "int8": _session(image_int8, threads)}
    names = [o.name for o in sessions["fp32"].get_outputs()]
    image_ms: dict[str, list[float]] = {k: [] for k in sessions}
    outputs: dict[str, list[list[np.ndarray]]] = {k: [] for k in sessions}
    for s in sessions.values():
        s.run(names, {"rgbd": test[0]})
    prog = Progress(args.runs * len(test) * 2, "image encoder fp32 / int8")
    for r in range(args.runs):
        for x in test:
            for k, s in sessions.items():
                t = time.perf_counter()
                out = s.run(names, {"rgbd": x})
                image_ms[k].append((time.perf_counter() - t) * 1000.0)
                if r == 0:
                    outputs[k].append([o[0] for o in out])
                prog.update()
    levels = len(names)
    image_err = [_relative_error(np.concatenate([o[lv] for o in outputs["fp32"]]),
                                 np.concatenate([o[lv] for o in outputs["int8"]])) for lv in range(levels)]

    # ---- mesh encoder: interleaved timing on the whole scene, per-level error
    mesh = bench.mesh
    v, f = mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32)
    center, scale = normalisation(v)
    feed = {"features": vertex_features(v, vertex_normals(v, f), mesh.colors, mesh.semantic_colors, center,
                                        scale).astype(np.float32),
            "neighbours": neighbour_lists(f, len(v), bundle.neighbours).astype(np.int64)}
    mesh_sessions = {"fp32": _session(mesh_fp32, threads, arena=False),
                     "int8": _session(mesh_int8, threads, arena=False)}
    mesh_s: dict[str, list[float]] = {k: [] for k in mesh_sessions}
    embeddings: dict[str, np.ndarray] = {}
    prog = Progress(args.runs * 2, "mesh encoder fp32 / int8")
    for _ in range(args.runs):
        for k, s in mesh_sessions.items():
            t = time.perf_counter()
            embeddings[k] = s.run(["embeddings"], feed)[0].astype(np.float16)
            mesh_s[k].append(time.perf_counter() - t)
            prog.update()
    mesh_err = [_relative_error(embeddings["fp32"][:, sl].astype(np.float32),
                                embeddings["int8"][:, sl].astype(np.float32))
                for sl in bundle.level_slices]

    # ---- what routing's first decision makes of it: the level-0 kept set, fp32 vs int8 (both encoders)
    cfg, overlaps = RoutingConfig(), []
    e0 = {k: np.ascontiguousarray(e[:, bundle.level_slices[0]]) for k, e in embeddings.items()}
    for i in range(len(test)):
        kept = {k: set(level0_keep(bundle.in_image_probability(e0[k], outputs[k][i][0][0]), cfg).tolist())
                for k in ("fp32", "int8")}
        overlaps.append(len(kept["fp32"] & kept["int8"]) / max(len(kept["fp32"] | kept["int8"]), 1))

    figures = {"machine": info, "model": os.path.basename(path), "threads": threads, "onnxruntime": ort.__version__,
               "image": {k: common.summarise(x) for k, x in image_ms.items()},
               "image_int8_speedup": float(np.median(image_ms["fp32"]) / np.median(image_ms["int8"])),
               "image_level_error": image_err,
               "mesh_vertices": int(len(v)), "mesh_s": {k: float(np.median(x)) for k, x in mesh_s.items()},
               "mesh_int8_speedup": float(np.median(mesh_s["fp32"]) / np.median(mesh_s["int8"])),
               "mesh_level_error": mesh_err,
               "level0_kept_jaccard": common.summarise(overlaps),
               "file_mb": {"image_fp32": os.path.getsize(image_fp32) / 2**20,
                           "image_int8": os.path.getsize(image_int8) / 2**20,
                           "mesh_fp32": os.path.getsize(mesh_fp32) / 2**20,
                           "mesh_int8": os.path.getsize(mesh_int8) / 2**20}}
    _report(figures)
    common.write_json(args.out, figures)
    return 0


def _relative_error(a: np.ndarray, b: np.ndarray) -> dict:
    """Median and p95 over rows of |a - b| / |a| (rows: cells or vertices)."""
    a, b = a.reshape(-1, a.shape[-1]).astype(np.float32), b.reshape(-1, b.shape[-1]).astype(np.float32)
    rel = np.linalg.norm(a - b, axis=1) / np.maximum(np.linalg.norm(a, axis=1), 1e-9)
    return {"median": float(np.median(rel)), "p95": float(np.percentile(rel, 95))}


def _report(fig: dict) -> None:
    m = fig["machine"]
    rows = [["image encoder (ms per frame)", fig["image"]["fp32"]["median"], fig["image"]["int8"]["median"],
             fig["image_int8_speedup"], max(e["median"] for e in fig["image_level_error"]),
             max(e["p95"] for e in fig["image_level_error"])],
            [f"mesh encoder (s per {fig['mesh_vertices']} vertices)", fig["mesh_s"]["fp32"], fig["mesh_s"]["int8"],
             fig["mesh_int8_speedup"], max(e["median"] for e in fig["mesh_level_error"]),
             max(e["p95"] for e in fig["mesh_level_error"])]]
    print(common.table(["network", "float32", "int8", "speed-up", "worst level rel err (median)", "(p95)"], rows,
                       title=f"int8 against float32 ({m['cores']} cores, {m['cpu_model']}, {fig['threads']} threads)"))
    print("image encoder relative error per level (median): "
          + ", ".join(f"{e['median']:.3f}" for e in fig["image_level_error"]))
    j = fig["level0_kept_jaccard"]
    print(f"level-0 kept vertices, int8 vs float32 encoders: Jaccard overlap median {j['median']:.3f}, "
          f"lowest {j['min']:.3f} over {j['n']} frames")
