"""`reloc bench NAME ...`: a dispatcher over sub-benchmarks.

Each sub-benchmark is a module with `add_arguments(parser)` and `run(args) -> int`, registered
in BENCHES; its module must stay light to import (heavy imports inside `run`), since every
registered module is imported to build the parser.
"""
from __future__ import annotations

import argparse
import importlib

BENCHES: dict[str, tuple[str, str]] = {
    "solver": ("tools.bench.solver", "RANSAC + Kabsch + ICP on 4,000 correspondences (median latency)"),
    "stages": ("tools.bench.stages", "per-stage latency of one localisation (median, p95) and the encoder share"),
    "http": ("tools.bench.http", "end-to-end HTTP latency and throughput vs concurrency and worker processes"),
    "registration": ("tools.bench.registration", "registration time and resident memory vs vertex count"),
    "scenes": ("tools.bench.scenes", "many scenes in Redis, bounded worker cache: latency on hit vs miss"),
    "quantize": ("tools.bench.quantize", "int8 encoders (onnxruntime's quantiser) against float32: speed, fidelity"),
    "jobs": ("tools.bench.jobs", "localisation p50/p95 with and without a registration worker beside the API"),
    "fuse": ("tools.bench.fuse", "registration from an RGB-D scan archive (TSDF fusion) against the shipped mesh"),
    "track": ("tools.bench.track", "tracking with the previous answer as prior: latency and accuracy against the "
                                   "global search, and a wrong prior"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", required=True, metavar="NAME")
    for name, (module, help_text) in BENCHES.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_bench_module=module)
        importlib.import_module(module).add_arguments(p)


def run(args: argparse.Namespace) -> int:
    return int(importlib.import_module(args._bench_module).run(args) or 0)
