"""The focal length, principal point and pose of a dataset's colour camera, fitted on its train
split, where its known poses are another camera's (7-Scenes: the depth camera's).

1. Intrinsics: the frame's cells are matched with the cells of a render of the scene's mesh at
   the true pose ('colour''s render matching, at the true pose), and the pinhole
   u = f X / Z + cx, v = f Y / Z + cy is fitted to the matched points by least squares, the
   worst 40 % of matches left out; repeated from the fitted camera until it settles.
2. Pose: 'colour' localises the same frames without depth in that camera; the colour camera's
   pose in the depth camera's frame is the median offset (rotation vector and translation) of
   the answers within `--near` metres of the known poses. `--render-match-only` takes answers
   placed by render matching alone, as the constants of `scenes/sevenscenes.py` are: on the
   kitchen, the offset fitted to the photometrically aligned answers of the train half (1.8 deg
   of yaw and 6 cm sideways from it, along the trade of rotation for translation at its depth)
   places the test half worse.

The cell matches pull the intrinsics towards the camera they are rendered in (the encoder is
trained on aligned pairs and favours the render cell at the frame cell's own place), so the fit
stops short of the true focal length by a part of its start's error; the fitted pose absorbs
most of what is left along the optical axis, and 'colour''s accuracy on the fitted camera changes
little across a few per cent of focal length.

Used where the colour camera is not the depth camera whose intrinsics a dataset gives (7-Scenes):
`python -m tools.eval.colour_camera ../shared/data/7scenes-redkitchen --stride 6 --render-match-only`.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np


def fit(data: str, split: str, stride: int, rounds: int, start_focal: float, near: float, views: int | None = None,
        render_match_only: bool = False) -> tuple[float, float, float, np.ndarray, np.ndarray]:
    """f, cx, cy and the colour camera's pose in the known camera's frame (rotation vector in
    degrees, translation in metres); `views`: the renders 'gatsloc' learns the mesh from (None:
    its default); render_match_only: the pose from 'colour''s answers placed by render matching
    alone (five rounds, 8 to 2 px, no photometric alignment)."""
    from scipy.spatial.transform import Rotation

    from core.geometry import Intrinsics, invert_rigid
    from methods import build
    from methods.base import Artifacts, Frame
    from methods.colour import mutual_pairs, render_cells
    from methods.gatsloc.encoder import grid_input
    from scenes import open_dataset
    from service.scene.registration import load_record, prepare_record

    ds = open_dataset(data)
    seq = ds.sequences(split=split)[0]
    learn = {} if views is None else {"learn": {"views": views}}
    overrides: dict = {"gatsloc": learn}
    if render_match_only:
        overrides |= {"photometric": {"widths": []}, "refine_px": [8.0, 6.0, 4.0, 3.0, 2.0]}
    gatsloc, colour = build("gatsloc", overrides=learn), build("colour", overrides=overrides)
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
            uv, real, z = render_cells(gi, render.depth)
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
    scene.states["colour"] = state
    offsets = []
    for frame in frames:
        out = colour.localize(Frame(frame.color, np.zeros_like(frame.depth), Intrinsics(f, f, cx, cy, w, h)), scene)
        if out.world_from_camera is not None and \
                np.linalg.norm(out.world_from_camera[:3, 3] - frame.world_from_camera[:3, 3]) < near:
            offsets.append(invert_rigid(frame.world_from_camera) @ out.world_from_camera)
    if not offsets:
        raise SystemExit("no frame was localised near its known pose: no colour camera pose")
    d = np.stack(offsets)
    rotvec = np.median(Rotation.from_matrix(d[:, :3, :3]).as_rotvec(), axis=0)
    t = np.median(d[:, :3, 3], axis=0)
    print(f"colour camera pose from {len(d)} of {len(frames)} frames: rotation vector "
          f"{np.degrees(rotvec).round(2).tolist()} deg, translation {t.round(3).tolist()} m", file=sys.stderr)
    return f, cx, cy, np.degrees(rotvec), t


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data")
    p.add_argument("--split", default="train")
    p.add_argument("--stride", type=int, default=6, help="every K-th frame of the split")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--start-focal", type=float, default=525.0)
    p.add_argument("--near", type=float, default=0.15, help="answers within this many metres give the pose")
    p.add_argument("--render-match-only", action="store_true",
                   help="the pose from answers placed by render matching alone (no photometric alignment)")
    args = p.parse_args(argv)
    f, cx, cy, rotvec_deg, t = fit(args.data, args.split, args.stride, args.rounds, args.start_focal, args.near,
                                   render_match_only=args.render_match_only)
    print(f"f {f:.1f} cx {cx:.1f} cy {cy:.1f} rotation_deg {rotvec_deg.round(2).tolist()} translation_m "
          f"{t.round(3).tolist()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
