"""`reloc routing`: how the 'gatsloc' routing does on frames with known poses,
measured on the runtime path (the model card's per-level table and figure).

Per frame, against the true pose:
- seen rows: table rows whose point projects into the frame in front of its depth (within
  5 cm): what the frame can see;
- coarse gate: share of the rows kept by the coarse cells that are seen (precision), and share
  of seen rows that their own true coarse cell kept (true-cell recall);
- fine level: share of final matches in their true fine cell, or next to it;
- correspondences: share within 5 and 10 cm of their world point under the true pose;
- RANSAC: its pose within 5 cm and 5 degrees before ICP; the answer's after ICP.
The figure redraws the paper's appendix figure for one frame: the cells each level keeps and
where the final correspondences land.

    reloc routing data/heldout --split test --stride 10 --out eval-routing.json \
        --figure docs/routing.png
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from core.geometry import invert_rigid, project, rotation_error_deg, transform_points
from core.progress import Progress
from core.timing import StageClock
from methods.base import Frame as Query
from methods.gatsloc.encoder import COARSE_STRIDE, FINE_STRIDE, grid_input
from scenes import open_dataset
from tools.eval.methods import OursMethod, SceneAssets


def frame_report(method, scene, frame) -> tuple[dict, dict]:  # type: ignore[no-untyped-def]
    state = scene.state(method.name)
    q = Query(frame.color, frame.depth, frame.intrinsics)
    clock = StageClock()
    est, m = method.hypothesis(q, scene, clock)
    gi = grid_input(frame.color, frame.depth, frame.intrinsics)
    gt = frame.world_from_camera
    pts = state.table.points.astype(np.float64)
    cam = transform_points(invert_rigid(gt), pts)
    uv, z = project(cam, gi.intrinsics)
    h, w = gi.depth.shape
    u, v = np.floor(uv[:, 0] + 0.5).astype(np.int64), np.floor(uv[:, 1] + 0.5).astype(np.int64)
    inside = (z > 0.05) & (u >= 0) & (v >= 0) & (u < w) & (v < h)
    seen = np.zeros(len(pts), bool)
    idx = np.flatnonzero(inside)
    d = gi.depth[v[idx], u[idx]]
    seen[idx] = (d > 0) & (np.abs(d - z[idx]) < 0.05)
    wc = gi.x.shape[3] // COARSE_STRIDE
    wf = gi.x.shape[3] // FINE_STRIDE
    true_coarse = np.where(seen, (v // COARSE_STRIDE) * wc + u // COARSE_STRIDE, -1)
    true_fine = np.where(seen, (v // FINE_STRIDE) * wf + u // FINE_STRIDE, -1)
    kept = np.unique(m.gate_row)
    # seen rows routed to their own coarse cell by the gate
    n_cells = (gi.x.shape[2] // COARSE_STRIDE) * wc
    pairs = set((m.gate_row * n_cells + m.gate_cell).tolist())
    seen_rows = np.flatnonzero(seen)
    recall = float(np.mean([int(r * n_cells + true_coarse[r]) in pairs for r in seen_rows])) if len(seen_rows) else 0.0
    tf = true_fine[m.row]
    fine_exact = float(np.mean(tf == m.cell)) if len(m) else 0.0
    dr = np.abs(tf // wf - m.cell // wf)
    dc = np.abs(tf % wf - m.cell % wf)
    fine_near = float(np.mean((tf >= 0) & (dr <= 1) & (dc <= 1))) if len(m) else 0.0
    err = np.linalg.norm(transform_points(gt, m.camera) - m.world, axis=1) if len(m) else np.zeros(0)
    out = method.localize(q, scene)

    def right(pose: np.ndarray | None) -> bool:
        if pose is None:
            return False
        return bool(np.linalg.norm(pose[:3, 3] - gt[:3, 3]) <= 0.05
                    and rotation_error_deg(pose[:3, :3], gt[:3, :3]) <= 5.0)

    row = {"frame": frame.name, "seen_rows": int(seen.sum()), "table_rows": len(pts),
           "gate_kept": len(kept), "gate_precision": float(seen[kept].mean()) if len(kept) else 0.0,
           "gate_recall_true_cell": recall, "matches": len(m), "fine_true_cell": fine_exact,
           "fine_true_or_adjacent": fine_near,
           "inliers_5cm": float(np.mean(err < 0.05)) if len(err) else 0.0,
           "inliers_10cm": float(np.mean(err < 0.10)) if len(err) else 0.0,
           "ransac_right": right(est.world_from_camera), "answer_right": right(out.world_from_camera),
           "timing_ms": dict(clock.times)}
    pictures = {"color": frame.color, "gi": gi, "matches": m, "err": err, "seen": seen, "true_coarse": true_coarse}
    return row, pictures


def summary(rows: list[dict]) -> dict:
    keys = ["gate_precision", "gate_recall_true_cell", "fine_true_cell", "fine_true_or_adjacent", "inliers_5cm",
            "inliers_10cm", "ransac_right", "answer_right", "matches", "seen_rows", "gate_kept", "table_rows"]
    return {k: float(np.mean([float(r[k]) for r in rows])) for k in keys} | {"frames": len(rows)}


def figure(pic: dict, path: str, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gi, m = pic["gi"], pic["matches"]
    h, w = gi.depth.shape
    from methods.paper.preprocess import resize_color

    img = resize_color(pic["color"], w, h)
    wc, wf = gi.x.shape[3] // COARSE_STRIDE, gi.x.shape[3] // FINE_STRIDE
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    # level 1/16: how many rows each coarse cell kept are really seen in it
    seen, true_coarse = pic["seen"], pic["true_coarse"]
    grid = np.full((gi.x.shape[2] // COARSE_STRIDE, wc), np.nan)
    for c in np.unique(m.gate_cell):
        rows = m.gate_row[m.gate_cell == c]
        grid[c // wc, c % wc] = float(np.mean(seen[rows] & (true_coarse[rows] == c)))
    ax[0].imshow(img)
    ax[0].set_title("frame")
    im = ax[1].imshow(grid, vmin=0, vmax=1, cmap="viridis")
    ax[1].set_title("coarse cells: share of kept rows truly there")
    fig.colorbar(im, ax=ax[1], fraction=0.03)
    ax[2].imshow(img)
    if len(m):
        u = (m.cell % wf + 0.5) * FINE_STRIDE
        v = (m.cell // wf + 0.5) * FINE_STRIDE
        good = pic["err"] < 0.10
        ax[2].scatter(u[~good], v[~good], s=6, c="red", label="> 10 cm")
        ax[2].scatter(u[good], v[good], s=6, c="lime", label="<= 10 cm")
        ax[2].legend(loc="lower right", fontsize=7)
    ax[2].set_title("fine matches (1/8) and their error")
    for a in ax:
        a.set_axis_off()
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data")
    p.add_argument("--split", default="test")
    p.add_argument("--held-out", action="store_true", help="only held-out scenes")
    p.add_argument("--stride", type=int, default=10)
    p.add_argument("--models-root", default="models")
    p.add_argument("--preset", default="")
    p.add_argument("--out", required=True)
    p.add_argument("--figure", default=None)


def run(args: argparse.Namespace) -> int:
    ds = open_dataset(args.data)
    seqs = ds.sequences(args.split, True if args.held_out else None)
    method = OursMethod(None, args.models_root, 0, "gatsloc", preset=args.preset)
    todo = sum(len(ds.frame_names(s)[::args.stride]) for s in seqs)
    prog = Progress(todo, "routing")
    rows: list[dict] = []
    shown = None
    prepared = None
    for seq in seqs:
        if prepared != seq.scene:
            mesh = ds.reference_mesh(seq.scene)
            frame0 = ds.load_frame(seq, ds.frame_names(seq)[0])
            method.prepare(SceneAssets.build(seq.scene, mesh, frame0.intrinsics))
            prepared = seq.scene
        for frame in ds.frames(seq, args.stride):
            row, pic = frame_report(method.method, method.scene, frame)
            rows.append(row)
            if shown is None:
                shown = (pic, frame.name)
            prog.update(1, f"answer right {np.mean([r['answer_right'] for r in rows]):.2f}")
    report = {"data": args.data, "split": args.split, "stride": args.stride, "summary": summary(rows), "frames": rows}
    with open(args.out, "w") as fh:
        json.dump(report, fh, indent=1)
    print(json.dumps(report["summary"], indent=1))
    if args.figure and shown is not None:
        figure(shown[0], args.figure, f"{args.data} {shown[1]}")
    return 0

