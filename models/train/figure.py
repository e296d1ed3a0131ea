"""Per-level routing rates of an exported model on a dataset split (the paper's Fig. 5 and
appendix), measured through the runtime path (ONNX + numpy routing), and the routing figure
of one frame.

    python -m models.train.figure --model models/gatsloc-cpu --data data/synth-small \
        --held-out --out docs/routing.png --json rates.json [--start-level 3]

Rates at level l, over the frames: `in_image` = surviving vertices that the frame really
sees (projection + depth test) / surviving vertices; `true_cell` = seen survivors with their
true level-l cell among their candidates / seen survivors; `recall` = seen survivors / seen
vertices. `final_px` = median pixel error of final hypotheses of seen vertices.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from core.geometry import NUM_LEVELS
from methods.paper.encoders import ModelBundle
from methods.paper.routing import Routed, RoutingConfig, route
from models.train.data import mesh_inputs
from models.train.labels import frame_labels
from scenes import open_dataset


def level_rates(routed: Routed, labels, n_vertices: int) -> dict[str, list[float]]:
    """Per-level rates of one routed frame (routed needs keep_trace=True)."""
    visible = np.zeros(n_vertices, bool)
    visible[labels.vertex] = True
    row = np.full(n_vertices, -1, np.int64)
    row[labels.vertex] = np.arange(len(labels))
    out = {"kept": [], "in_image": [], "true_cell": [], "recall": []}
    for level, (hv, hc) in enumerate(routed.trace):
        kept = np.unique(hv)
        seen = kept[visible[kept]]
        out["kept"].append(float(len(kept)))
        out["in_image"].append(len(seen) / len(kept) if len(kept) else float("nan"))
        out["recall"].append(len(seen) / max(len(labels), 1))
        vis_h = visible[hv]
        hit = hc[vis_h] == labels.cells[row[hv[vis_h]], level]
        good = np.unique(hv[vis_h][hit])
        out["true_cell"].append(len(good) / len(seen) if len(seen) else float("nan"))
    return out


def scene_state(bundle: ModelBundle, mesh, adapt: bool):
    """(embeddings, views or None) of a scene: the mesh encoder's embeddings as the paper
    method's registration computes them, or with `adapt` those of `methods.paper.adapt` and
    its views."""
    inp = mesh_inputs(mesh, bundle.neighbours)
    emb = bundle.embed_mesh(inp["features"], inp["neighbours"])
    if not adapt:
        return emb, None
    from methods.paper.adapt import adapt_scene
    return adapt_scene(bundle, mesh.vertices, mesh.faces, mesh.colors, mesh.up, emb)


def _route(bundle, emb, views, image, config, gate_k: int = 4):
    cand = None
    if views is not None:
        from methods.paper.adapt import gate_vertices
        cand = gate_vertices(views, image, gate_k)
    return route(bundle, emb, image, _with_trace(config), candidates=cand)


def _final_rates(r: Routed, lab, n_vertices: int, px: float = 16.0) -> tuple[float | None, float]:
    """Median pixel error of final hypotheses of seen vertices, and the share of all final
    hypotheses that are seen vertices within `px` net-image pixels of the truth (what the
    pose solver's inlier ratio will be at best)."""
    row = np.full(n_vertices, -1, np.int64)
    row[lab.vertex] = np.arange(len(lab))
    vis = row[r.vertex_index] >= 0
    if not np.any(vis):
        return None, 0.0
    err = np.linalg.norm(r.uv[vis] - lab.uv[row[r.vertex_index[vis]]], axis=1)
    return float(np.median(err)), float((err < px).sum() / max(len(r), 1))


def evaluate(bundle: ModelBundle, root: str, held_out: bool, split: str | None, max_frames: int,
             stride: int, variants: dict[str, tuple[RoutingConfig, bool]], max_scenes: int = 4) -> dict:
    """Per-level rates for each named variant (routing config, adapted or not) on the same frames."""
    ds = open_dataset(root)
    seqs = [s for s in ds.sequences(split=split, held_out=held_out) if s.split != "train" or split == "train"]
    by_scene: dict[str, list] = {}
    for s in seqs:
        by_scene.setdefault(s.scene, []).append(s)
    acc = {name: {"frames": [], "px": [], "inl": [], "ms": []} for name in variants}
    for scene, ss in sorted(by_scene.items())[:max_scenes]:
        mesh = ds.reference_mesh(scene)
        states = {}
        for adapt in sorted({a for _, a in variants.values()}):
            states[adapt] = scene_state(bundle, mesh, adapt)
        for seq in ss:
            for name in ds.frame_names(seq)[::stride][:max_frames]:
                fr = ds.load_frame(seq, name)
                nf = bundle.prepare(fr.color, fr.depth, fr.intrinsics)
                lab = frame_labels(mesh.vertices, fr.world_from_camera, nf)
                image = bundle.encode_image(nf)
                for vname, (config, adapt) in variants.items():
                    emb, views = states[adapt]
                    t = time.perf_counter()
                    r = _route(bundle, emb, views, image, config)
                    a = acc[vname]
                    a["ms"].append(1000 * (time.perf_counter() - t))
                    a["frames"].append(level_rates(r, lab, len(mesh.vertices)))
                    px, inl = _final_rates(r, lab, len(mesh.vertices))
                    if px is not None:
                        a["px"].append(px)
                    a["inl"].append(inl)
    out = {}
    for vname, (config, adapt) in variants.items():
        a = acc[vname]
        summary = {k: [float(np.nanmean([f[k][level] for f in a["frames"]])) for level in range(NUM_LEVELS)]
                   for k in ("kept", "in_image", "true_cell", "recall")}
        summary.update(frames=len(a["frames"]), final_px_median=float(np.median(a["px"])) if a["px"] else None,
                       final_within_16px=float(np.mean(a["inl"])) if a["inl"] else None,
                       route_ms=float(np.mean(a["ms"])) if a["ms"] else None, adapted=adapt,
                       config={"start_level": config.start_level, "candidates": list(config.candidates),
                               "in_image_threshold": config.in_image_threshold,
                               "min_in_image": config.min_in_image, "max_in_image": config.max_in_image,
                               "confidence_threshold": list(config.confidence_threshold)})
        out[vname] = summary
    return out


VARIANTS = {
    "paper": (RoutingConfig(), False),
    "start3": (RoutingConfig(start_level=3), False),
    "adapt_gate": (RoutingConfig(start_level=4), True),
}


def _with_trace(cfg: RoutingConfig) -> RoutingConfig:
    from dataclasses import replace
    return replace(cfg, keep_trace=True)


def draw(bundle: ModelBundle, root: str, out_png: str, config: RoutingConfig, held_out: bool = True,
         frame_index: int = 0, adapt: bool = False) -> dict:
    """The figure for one frame: the surviving hypotheses at levels 1, 2, 4, 6, each drawn in
    the cell it was routed to (green: a vertex the frame sees, in its true cell; orange: seen,
    wrong cell; red: not seen at all), the frame, and the per-level rates."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from core.geometry import pixel_of_cell

    ds = open_dataset(root)
    seqs = [s for s in ds.sequences(held_out=held_out) if s.split != "train"] or ds.sequences()
    seq = seqs[0]
    mesh = ds.reference_mesh(seq.scene)
    emb, views = scene_state(bundle, mesh, adapt)
    name = ds.frame_names(seq)[frame_index]
    fr = ds.load_frame(seq, name)
    nf = bundle.prepare(fr.color, fr.depth, fr.intrinsics)
    lab = frame_labels(mesh.vertices, fr.world_from_camera, nf)
    r = _route(bundle, emb, views, bundle.encode_image(nf), config)
    rates = level_rates(r, lab, len(mesh.vertices))
    row = np.full(len(mesh.vertices), -1, np.int64)
    row[lab.vertex] = np.arange(len(lab))
    fig, axes = plt.subplots(2, 3, figsize=(15, 6.5))
    jitter = np.random.default_rng(0)
    for ax, level in zip(axes.flat, (1, 2, 4, 6), strict=False):
        hv, hc = r.trace[level]
        ax.imshow(nf.color)
        seen = row[hv] >= 0
        good = np.zeros(len(hv), bool)
        good[seen] = hc[seen] == lab.cells[row[hv[seen]], level]
        # each surviving (vertex, cell) hypothesis drawn inside the cell it was routed to
        rows_l, cols_l = bundle.level_shapes[level]
        centre = pixel_of_cell(hc, jitter.uniform(0.1, 0.9, (len(hc), 2)), level)
        for mask, colour in ((~seen, "red"), (seen & ~good, "orange"), (good, "lime")):
            ax.scatter(centre[mask, 0], centre[mask, 1], s=1.5, c=colour)
        ax.set_xlim(0, 512), ax.set_ylim(288, 0)
        kept = len(np.unique(hv))
        ax.set_title(f"level {level} ({rows_l}x{cols_l}): {kept} vertices kept, "
                     f"{100 * np.nan_to_num(rates['in_image'][level]):.0f}% seen, "
                     f"{100 * np.nan_to_num(rates['true_cell'][level]):.0f}% of those in true cell", fontsize=8)
        ax.axis("off")
    axes.flat[4].imshow(nf.color)
    axes.flat[4].set_title(f"{seq.sequence} {name}", fontsize=9)
    axes.flat[4].axis("off")
    ax = axes.flat[5]
    lv = np.arange(NUM_LEVELS)
    ax.bar(lv - 0.2, rates["in_image"], 0.4, label="kept and seen")
    ax.bar(lv[1:] + 0.2, np.nan_to_num(rates["true_cell"][1:]), 0.4, label="seen, in true cell")
    ax.set_xticks(lv), ax.set_xlabel("level"), ax.set_ylim(0, 1), ax.legend(fontsize=8)
    ax.set_title(f"{len(lab)} of {len(mesh.vertices)} vertices seen", fontsize=9)
    fig.suptitle(f"routing of {bundle.name} (start level {config.start_level}"
                 f"{', adapted + view gate' if adapt else ', paper'})")
    fig.tight_layout()
    fig.savefig(out_png, dpi=80)
    plt.close(fig)
    return rates


def main(model: str, data: str, out_png: str, held_out: bool = True, start_level: int = 1) -> int:
    bundle = ModelBundle.load(model)
    rates = draw(bundle, data, out_png, RoutingConfig(start_level=start_level), held_out)
    print(json.dumps({k: [round(x, 3) for x in v] for k, v in rates.items()}))
    print(f"wrote {out_png}")
    return 0


def _cli() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--held-out", action="store_true", help="held-out scenes (else the training scenes)")
    p.add_argument("--split", default=None, help="val | test (default: all but train)")
    p.add_argument("--frames", type=int, default=10, help="per sequence")
    p.add_argument("--stride", type=int, default=3)
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--variants", default="paper", help=f"comma list of {','.join(VARIANTS)}")
    p.add_argument("--out", default=None, help="figure PNG of the first frame (first variant)")
    p.add_argument("--json", default=None)
    a = p.parse_args()
    bundle = ModelBundle.load(a.model)
    variants = {v: VARIANTS[v] for v in a.variants.split(",")}
    res = evaluate(bundle, a.data, a.held_out, a.split, a.frames, a.stride, variants, a.scenes)
    for name, r in res.items():
        print(name, json.dumps({k: ([round(x, 3) for x in v] if isinstance(v, list) and v and isinstance(v[0], float)
                                    else v) for k, v in r.items() if k != "config"}))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"model": bundle.name, "version": bundle.meta.get("version"), "data": a.data,
                       "held_out": a.held_out, "split": a.split, "variants": res}, fh, indent=1)
    if a.out:
        cfg, adapt = next(iter(variants.values()))
        draw(bundle, a.data, a.out, cfg, a.held_out, adapt=adapt)
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(_cli())
