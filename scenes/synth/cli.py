"""`reloc synth`: generate a synthetic RGB-D dataset of changing rooms (resumable)."""
from __future__ import annotations

import os

# OpenBLAS worker threads spin on a shared, busy CPU and make small products much slower;
# open3d's ray casting already uses the cores. Must be set before numpy is imported.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys
import time

from scenes.synth.looks import LOOKS
from scenes.synth.rooms import KINDS
from scenes.synth.writer import write_dataset


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="dataset root folder (created; finished sequences are kept)")
    parser.add_argument("--scenes", type=int, default=3, help="number of scenes (rooms, halls or suites)")
    parser.add_argument("--configs", type=int, default=3, help="configurations per room (01 = reference)")
    parser.add_argument("--frames", type=int, default=50, help="frames per sequence")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--held-out", type=int, default=1, help="the last K scenes are held out of training")
    parser.add_argument("--cameras", choices=("handheld", "envelope", "tracked"), default="handheld",
                        help="envelope: the changed configurations' frames are poses anywhere in the room (low, "
                             "high, pitched, rolled) instead of a handheld walk; tracked: a handheld walk sampled "
                             "densely, as a tracking client sends frames (12 frames between its key poses)")
    parser.add_argument("--kind", choices=KINDS, default="room",
                        help="room: 3 x 3 m up to 36 m^2; hall: an open-plan hall of 150 m^2 or more "
                             "(12.5-16 x 8-12 m, 3-4.5 m high); suite: 2-4 rooms joined by doorways, 45-90 m^2 "
                             "in all (8-12 x 5.5-8 m, 2.4-3 m high)")
    parser.add_argument("--look", choices=tuple(LOOKS), default="classic",
                        help="the palette, texture families and light the rooms are made in: classic (every "
                             "other set's) or stark (harder, more saturated colours, marble, hexagonal tiles, "
                             "concrete and wallpaper motifs on half the surfaces, dimmer ambient, more lamps)")


def run(args: argparse.Namespace) -> int:
    t0 = time.monotonic()
    write_dataset(args.out, args.scenes, args.configs, args.frames, args.seed, args.width, args.height,
                  args.held_out, log=lambda s: print(s, file=sys.stderr, flush=True), cameras=args.cameras,
                  kind=args.kind, look=args.look)
    print(f"wrote {args.out}: {args.scenes} scenes x {args.configs} configurations x {args.frames} frames "
          f"in {time.monotonic() - t0:.1f} s")
    return 0
