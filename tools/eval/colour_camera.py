"""The focal length and principal point of a dataset's colour camera, fitted on its train split:
for frames with known poses (the depth camera's), the frame's cells are matched with the cells of
a render of the scene's mesh at the true pose ('colour''s render matching, at the true pose), and
the pinhole u = f X / Z + cx, v = f Y / Z + cy is fitted to the matched points by least squares,
the worst 40 % of matches left out; repeated from the fitted camera until it settles.

Used where the colour camera is not the depth camera whose intrinsics a dataset gives (7-Scenes):
`python -m tools.eval.colour_camera ../shared/data/7scenes-redkitchen --stride 6`.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np


def fit(data: str, split: str, stride: int, rounds: int, start_focal: float) -> tuple[float, float, float]:
    from core.geometry import Intrinsics
    from methods import build
    from methods.base import Artifacts
    from methods.colour import mutual_pairs
    from methods.gatsloc.encoder import FINE_STRIDE, cell_centres, grid_input
    from scenes import open_dataset
    from service.scene.registration import load_record, prepare_record

    ds = open_dataset(data)
    seq = ds.sequences(split=split)[0]
    gatsloc, colour = build("gatsloc"), build("colour")
    record = prepare_record(ds.reference_mesh(seq.scene), [gatsloc], seq.scene)
    record.version = 1
    scene = load_record(record, [gatsloc])
    scene.artifacts["colour"] = Artifacts()
    state = colour.load(scene)
    frames = [ds.load_frame(seq, n) for n in ds.frame_names(seq)[::stride]]
    w, h = frames[0].intrinsics.width, frames[0].intrinsics.height
    f, cx, cy = start_focal, frames[0].intrinsics.cx, frames[0].intrinsics.cy
    for r in range(rounds):
        rows, rhs = [], []
        for frame in frames:
            gi = grid_input(frame.color, None, Intrinsics(f, f, cx, cy, w, h))
            fine, _ = state.encoder.encode(gi.x)
            intr = gi.intrinsics
            render = state.renderer.render(frame.world_from_camera, intr, with_vertex=False)
            rendered, _ = state.encoder.encode(grid_input(render.color, render.depth, intr).x)
            hf, wf = gi.grid_shape
            uv = cell_centres(hf, wf, FINE_STRIDE)
            iu, iv = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
            real = np.flatnonzero(iv < gi.depth.shape[0])
            z = np.zeros(len(uv), np.float32)
            z[real] = render.depth[iv[real], iu[real]]
            q, c = mutual_pairs(fine, rendered, real, z, colour.config.min_similarity)
            # the render's surface point in the (true) camera frame, and the frame's pixel
            x, y = (uv[c, 0] - intr.cx) / intr.fx, (uv[c, 1] - intr.cy) / intr.fy
            scale = w / intr.width
            pu, pv = (uv[q, 0] + 0.5) * scale - 0.5, (uv[q, 1] + 0.5) * scale - 0.5
            # unknowns (f, cx, cy): u = f x + cx, v = f y + cy
            n = len(q)
            rows.append(np.concatenate([np.column_stack([x, np.ones(n), np.zeros(n)]),
                                        np.column_stack([y, np.zeros(n), np.ones(n)])]))
            rhs.append(np.concatenate([pu, pv]))
        a, b = np.concatenate(rows), np.concatenate(rhs)
        sol = np.linalg.lstsq(a, b, rcond=None)[0]
        for _ in range(3):
            err = np.abs(a @ sol - b)
            kept = err <= np.percentile(err, 60)
            sol = np.linalg.lstsq(a[kept], b[kept], rcond=None)[0]
        f, cx, cy = (float(v) for v in sol)
        print(f"round {r + 1}/{rounds}: f {f:.1f}, cx {cx:.1f}, cy {cy:.1f} ({len(b) // 2} matches)", file=sys.stderr)
    return f, cx, cy


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data")
    p.add_argument("--split", default="train")
    p.add_argument("--stride", type=int, default=6, help="every K-th frame of the split")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--start-focal", type=float, default=525.0)
    args = p.parse_args(argv)
    f, cx, cy = fit(args.data, args.split, args.stride, args.rounds, args.start_focal)
    print(f"f {f:.1f} cx {cx:.1f} cy {cy:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
