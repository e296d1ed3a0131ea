"""`reloc serve | worker | register | openapi | config | fuse | synth | eval | routing | results | train | train-grid |
export | bench | ui-shot | render-bench`

Each subcommand lives in its own module exposing `add_arguments(parser)` and `run(args)`;
this file only wires them, importing a module when its command runs so that `reloc serve`
never imports torch.
"""
from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("service.serve", "run the HTTP service"),
    "worker": ("service.worker", "run registration and learning jobs from the queue (RELOC_STORE=redis)"),
    "register": ("service.register_cmd", "register a scene with a running service, with a progress bar"),
    "openapi": ("service.openapi_cmd", "write the OpenAPI file generated from the app"),
    "config": ("service.config_cmd", "write the README's configuration reference generated from the settings"),
    "fuse": ("service.fuse_cmd", "fuse a mesh from an RGB-D scan (folder or archive), as a registration does"),
    "synth": ("scenes.synth.cli", "generate a synthetic RGB-D dataset of changing rooms"),
    "render-bench": ("scenes.synth.bench", "time the RGB-D renderer"),
    "results": ("tools.results", "run the evaluations and benchmarks and write docs/results.md"),
    "eval": ("tools.eval.run", "evaluate localisation on a dataset split (RIO10 metrics)"),
    "routing": ("tools.eval.routing", "measure the 'gatsloc' routing level by level on frames with known poses"),
    "train": ("models.train.cli", "train the GATs-Loc networks (PyTorch)"),
    "train-grid": ("models.train.grid_train", "train the generic grid encoder of 'gatsloc' (PyTorch)"),
    "export": ("models.train.export", "export trained networks to ONNX"),
    "bench": ("tools.bench.cli", "latency, throughput and scale benchmarks"),
    "ui-shot": ("tools.ui", "drive the /ui page in headless Chromium and save a screenshot"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reloc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        p.set_defaults(_module=module)
        if name in _chosen_commands():
            importlib.import_module(module).add_arguments(p)
    return parser


def _chosen_commands() -> set[str]:
    # Import only the module of the command being run (help for all lists the names).
    return {a for a in sys.argv[1:2] if a in COMMANDS}


def main(argv: list[str] | None = None) -> int:
    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    args = build_parser().parse_args()
    rc = importlib.import_module(args._module).run(args)
    return int(rc or 0)


if __name__ == "__main__":
    raise SystemExit(main())
