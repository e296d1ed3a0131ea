"""Encoder timings of an exported model in onnxruntime on this machine.

    python -m models.train.bench --model models/gatsloc-cpu [--vertices 100000]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from core.geometry import Intrinsics
from methods.paper.encoders import ModelBundle


def bench(model: str, vertices: int = 100000, runs: int = 20, threads: int = 2) -> dict:
    bundle = ModelBundle.load(model, threads=threads)
    rng = np.random.default_rng(0)
    nf = bundle.prepare(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
                        rng.uniform(0.5, 4.0, (480, 640)).astype(np.float32), Intrinsics(525, 525, 320, 240, 640, 480))
    for _ in range(3):
        bundle.encode_image(nf)
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        bundle.encode_image(nf)
        times.append(time.perf_counter() - t)
    # a mesh-like neighbourhood (a grid strip), so memory access is as local as on a real mesh
    idx = np.arange(vertices)
    offsets = np.array([-1, 1, -300, 300, -301, 301, -299, 299])[: bundle.neighbours]
    nbr = idx[:, None] + offsets[None]
    nbr = np.where((nbr >= 0) & (nbr < vertices), nbr, -1).astype(np.int32)
    feats = rng.normal(size=(vertices, 12)).astype(np.float32)
    t = time.perf_counter()
    bundle.embed_mesh(feats, nbr)
    mesh_s = time.perf_counter() - t
    return {"model": model, "threads": threads, "image_ms_median": 1000 * float(np.median(times)),
            "image_ms_p90": 1000 * float(np.percentile(times, 90)), "mesh_vertices": vertices, "mesh_s": mesh_s}


def _cli() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True)
    p.add_argument("--vertices", type=int, default=100000)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    print(json.dumps(bench(a.model, a.vertices, a.runs, a.threads)))
    return 0


if __name__ == "__main__":
    raise SystemExit(_cli())
