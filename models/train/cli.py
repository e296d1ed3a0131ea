"""`reloc train`: train the GATs-Loc networks on one or more datasets (background-friendly:
progress with ETA, checkpoints every few minutes, resumes when run again with the same --out).

    reloc train --data data/synth-train --out data/runs/cpu --steps1 1500 --steps2 400
    reloc train --data data/synth-train --out data/runs/cpu-kitchen --stage 3 --scene S --init CKPT
    reloc train --figure --model models/gatsloc-cpu --data data/synth-small --out fig.png
"""
from __future__ import annotations

import argparse
import json
import os

from models.train.networks import NetConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", nargs="+", required=True, help="dataset roots (scenes.open_dataset)")
    parser.add_argument("--out", required=True, help="run directory (checkpoint, logs, curve)")
    parser.add_argument("--steps1", type=int, default=1500)
    parser.add_argument("--steps2", type=int, default=400)
    parser.add_argument("--steps3", type=int, default=200)
    parser.add_argument("--stage", type=int, default=1, choices=(1, 2, 3), help="first stage to run")
    parser.add_argument("--scene", default=None, help="stage 3: the scene to refine on")
    parser.add_argument("--sequences", nargs="*", default=None,
                        help="stage 3: sequences to refine on (default: the scene's train split)")
    parser.add_argument("--init", default=None, help="checkpoint to start from (stage 2/3)")
    parser.add_argument("--train-splits", nargs="+", default=["train"],
                        help="splits of the training scenes to train on (e.g. train test: the later, "
                             "changed configurations teach moved objects; val stays for validation)")
    parser.add_argument("--stride", type=int, default=2, help="use every n-th frame")
    parser.add_argument("--max-frames", type=int, default=None, help="per sequence")
    parser.add_argument("--batch-frames", type=int, default=4)
    parser.add_argument("--patches", type=int, default=16, help="visible (and as many unseen) patches per frame")
    parser.add_argument("--patch-hops", type=int, default=2)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--width", type=float, default=NetConfig.width)
    parser.add_argument("--mesh-width", type=float, default=NetConfig.mesh_width)
    parser.add_argument("--tiny", action="store_true", help="the tiny network configuration")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--checkpoint-every", type=float, default=180.0, help="seconds")
    parser.add_argument("--time-limit", type=float, default=None, help="stop (and checkpoint) after N seconds")
    parser.add_argument("--cache", default="data/cache/train", help="label cache directory")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-validate", action="store_true", help="skip the teacher-forced validation at the end")
    parser.add_argument("--figure", action="store_true",
                        help="instead of training: routing figure of one held-out frame with --model")
    parser.add_argument("--model", default=None, help="model directory for --figure")


def _net_dict(args: argparse.Namespace) -> dict:
    cfg = NetConfig.tiny() if args.tiny else NetConfig(width=args.width, mesh_width=args.mesh_width)
    return cfg.to_dict()


def run(args: argparse.Namespace) -> int:
    from scenes import open_dataset

    if args.figure:
        from models.train.figure import main as figure_main
        return figure_main(args.model, args.data[0], args.out)

    from models.train.data import load_scene
    from models.train.train import TrainConfig, Trainer

    train_scenes, val_scenes = [], []
    for root in args.data:
        ds = open_dataset(root)
        cache = os.path.join(args.cache, os.path.basename(os.path.normpath(root)))
        seqs = [s for s in ds.sequences(held_out=False) if s.split in args.train_splits]
        if args.stage == 3:
            if not args.scene:
                raise SystemExit("--stage 3 needs --scene")
            seqs = [s for s in ds.sequences() if s.scene == args.scene
                    and (s.sequence in args.sequences if args.sequences else s.split == "train")]
        by_scene: dict[str, list] = {}
        for s in seqs:
            by_scene.setdefault(s.scene, []).append(s)
        for scene, ss in sorted(by_scene.items()):
            train_scenes.append(load_scene(ds, scene, ss, args.stride, cache, max_frames=args.max_frames))
        val = [s for s in ds.sequences(split="val", held_out=False)
               if args.stage != 3 or s.scene == args.scene]
        by_val: dict[str, list] = {}
        for s in val:
            by_val.setdefault(s.scene, []).append(s)
        for scene, ss in ([] if args.no_validate else sorted(by_val.items())[:4]):
            val_scenes.append(load_scene(ds, scene, ss, max(args.stride, 4), cache, max_frames=16))
    n_frames = sum(len(s.frames) for s in train_scenes)
    print(f"training on {len(train_scenes)} scenes, {n_frames} frames; validating on {len(val_scenes)} scenes",
          flush=True)
    cfg = TrainConfig(out=args.out, steps1=args.steps1, steps2=args.steps2, steps3=args.steps3, stage=args.stage,
                      batch_frames=args.batch_frames, patches=args.patches, patch_hops=args.patch_hops,
                      lr=args.lr, checkpoint_every_s=args.checkpoint_every, time_limit_s=args.time_limit,
                      seed=args.seed, threads=args.threads, net=_net_dict(args))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "train_config.json"), "w") as fh:
        json.dump({"args": {k: v for k, v in vars(args).items() if not k.startswith("_")},
                   "scenes": [s.name for s in train_scenes], "frames": n_frames}, fh, indent=1)
    Trainer(cfg, train_scenes, val_scenes, init=args.init).run()
    return 0
