"""`reloc eval DATA`: localise every frame of a split with each method, print the RIO10 table.

    reloc eval data/synth-small --split test --held-out --oracle --baseline fpfh --baseline retrieval \
        --stride 4 --out data/eval/synth-small.json --plots data/eval/plots --submission data/eval/ours.txt

Methods: 'ours' (the service's default method, 'views', which reads no network), 'paper' and
'hybrid' (--methods; they read the installed model, and fail when it is missing), 'oracle'
(--oracle), baselines 'fpfh' and 'retrieval' (--baseline). `--preset` picks the service
methods' presets. Per-frame results go to `<out>.frames.jsonl` as they come, so an interrupted
run continues where it stopped (same method settings, same frames). `--calibrate` fits the
confidence model of the primary method's feature set on its frames (use a validation split)
and stores it beside that method's code.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from datetime import UTC, datetime

import numpy as np

from core.progress import Progress
from tools.eval.methods import METHOD_NAMES, FpfhMethod, OracleMethod, OursMethod, RetrievalMethod, SceneAssets
from tools.eval.metrics import dcre, pose_errors, write_submission
from tools.eval.report import GROSS_M, build_report, flags_line, method_summary, table, timing_table

POSE_T, POSE_R = 0.05, 5.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", help="dataset folder (synthetic, RIO10 or 7-Scenes layout)")
    p.add_argument("--split", default="test", help="train | val | test (default test)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--held-out", dest="held_out", action="store_const", const=True, default=None,
                   help="only scenes never used for training")
    g.add_argument("--all", dest="held_out", action="store_const", const=None, help="every scene (default)")
    p.add_argument("--oracle", action="store_true", help="also run ground-truth correspondences through the solver")
    p.add_argument("--oracle-noise", type=float, default=0.01, help="metres of noise on oracle camera points")
    p.add_argument("--oracle-outliers", type=float, default=0.5, help="fraction of wrong oracle matches")
    p.add_argument("--baseline", action="append", choices=["fpfh", "retrieval"], default=[],
                   help="classical baseline to run beside ours (repeatable)")
    p.add_argument("--methods", nargs="+", choices=METHOD_NAMES, help="exactly these methods")
    p.add_argument("--model", help="installed model name for 'paper' and 'hybrid' (default: the default model)")
    p.add_argument("--models-root", default="models")
    p.add_argument("--preset", default="", help="the service methods' presets (RELOC_PRESET syntax: a name, or "
                                               "method=preset,...); the frames' signature records it")
    p.add_argument("--stride", type=int, default=1, help="every K-th frame of each sequence")
    p.add_argument("--max-frames", type=int, help="at most N frames in all, evenly spread")
    p.add_argument("--out", help="JSON report (default data/eval/<dataset>-<split>.json)")
    p.add_argument("--plots", help="folder for PNG plots")
    p.add_argument("--submission", help="RIO10 submission file of the primary method")
    p.add_argument("--calibrate", action="store_true", help="fit the confidence model on these frames")
    p.add_argument("--calibration-out", help="where --calibrate writes (default: the method's confidence.json)")
    p.add_argument("--calibrate-pool", action="store_true",
                   help="--calibrate on every cached frame of the method in <out>.frames.jsonl, whatever its "
                        "settings (e.g. several oracle outlier ratios), not only this run's")
    p.add_argument("--calibrate-also", nargs="+", default=[], metavar="FRAMES_JSONL",
                   help="--calibrate on these runs' cached frames too (the <out>.frames.jsonl of evaluations "
                        "of other sets: another generator's look, real frames), with this run's")
    p.add_argument("--score", choices=["msac", "inliers", "inverse_mse"], help="RANSAC score for the oracle")
    p.add_argument("--max-draws", type=int, help="RANSAC triplets drawn at most for the oracle (paper: 1024)")
    p.add_argument("--no-local-refine", action="store_true", help="oracle: no Kabsch refit on the inliers")
    p.add_argument("--no-icp", action="store_true", help="oracle: skip the ICP refinement")
    p.add_argument("--min-confidence", type=float, default=0.0,
                   help="report poses below this confidence as NaN (RIO10 penalises wrong poses, not NaN)")
    p.add_argument("--keyframes", metavar="SPLIT[/STRIDE]",
                   help="also run 'ours' with every STRIDE-th frame (default 5) of SPLIT of the same scene added "
                        "to its view index as keyframes (per-scene refinement), reported as 'ours+keyframes' (and "
                        "'gatsloc+keyframes', which learns from them, and so on for each method listed)")
    p.add_argument("--mesh-vertices", type=int, default=0, metavar="N",
                   help="register each scene's mesh decimated to about N vertices (quadric decimation, colours from "
                        "the nearest source vertex), as a coarser scan or a simplified model would be; 0 = as stored")
    p.add_argument("--gravity-noise", type=float, metavar="DEG",
                   help="the service methods' queries carry their true gravity turned by DEG degrees (a "
                        "direction drawn per frame), as a client's IMU reports it; the methods are named "
                        "'+gravity'")
    p.add_argument("--rgb-only", action="store_true",
                   help="the service methods' queries carry no depth (a client without a depth sensor); without "
                        "--methods, the method evaluated is 'colour', which the service answers such frames with")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache-dir", default="data/cache", help="render-and-retrieve databases")
    p.add_argument("--fresh", action="store_true", help="ignore cached per-frame results")


SERVICE_METHODS = ("ours", "paper", "hybrid", "gatsloc", "colour")


def _make_methods(args: argparse.Namespace) -> list:
    explicit = args.methods is not None
    first = "colour" if args.rgb_only else "ours"
    names = list(args.methods) if explicit else [first] + (["oracle"] if args.oracle else []) + list(args.baseline)
    methods = []
    if args.keyframes:
        # every service method listed gets a twin that also learns from the keyframes
        service = [n for n in names if n in SERVICE_METHODS] or ["ours"]
        names += [f"{n}+keyframes" for n in service]
    for name in dict.fromkeys(names):
        if name in SERVICE_METHODS:
            try:
                methods.append(OursMethod(args.model, args.models_root, args.seed,
                                          {"ours": "views"}.get(name, name), preset=args.preset,
                                          gravity_noise=args.gravity_noise, rgb_only=args.rgb_only))
            except RuntimeError as exc:
                if explicit or args.model:
                    raise
                print(f"warning: skipping {name!r}: {exc}", file=sys.stderr)
        elif name.endswith("+keyframes"):
            base = name.removesuffix("+keyframes")
            methods.append(OursMethod(args.model, args.models_root, args.seed, {"ours": "views"}.get(base, base),
                                      args.keyframes, args.preset, args.gravity_noise, args.rgb_only))
        elif name == "oracle":
            from core.ransac import RansacConfig

            r = RansacConfig()
            if args.score:
                r.score = args.score
            if args.max_draws:
                r.max_draws = args.max_draws
            if args.no_local_refine:
                r.refine_iterations = 0
            methods.append(OracleMethod(args.oracle_noise, args.oracle_outliers, r, None, not args.no_icp, args.seed))
        elif name == "fpfh":
            methods.append(FpfhMethod(args.seed))
        elif name == "retrieval":
            methods.append(RetrievalMethod(args.cache_dir, args.seed))
    if not methods:
        raise SystemExit("no method to evaluate (add --oracle or --baseline, or install a model for 'paper')")
    return methods


def _keyframes(ds, scene: str, spec: str) -> list[tuple]:
    """(colour, depth, intrinsics, world_from_camera) of every STRIDE-th frame of SPLIT of a scene."""
    split, _, stride = spec.partition("/")
    out = []
    for seq in ds.sequences(split):
        if seq.scene == scene:
            out.extend((f.color, f.depth, f.intrinsics, f.world_from_camera)
                       for f in ds.frames(seq, stride=int(stride or 5)) if f.world_from_camera is not None)
    if not out:
        raise SystemExit(f"--keyframes {spec}: no frames with poses in split {split!r} of scene {scene!r}")
    print(f"  {len(out)} keyframes of {scene} from split {split}", file=sys.stderr)
    return out


def _select_frames(ds, seqs, stride: int, max_frames: int | None) -> list[tuple]:
    items = [(seq, name) for seq in seqs for name in ds.frame_names(seq)[:: max(stride, 1)]]
    if max_frames and len(items) > max_frames:
        keep = np.unique(np.round(np.linspace(0, len(items) - 1, max_frames)).astype(int))
        items = [items[i] for i in keep]
    return items


def calibration_pool(records: dict[str, list[dict]], primary: str, cache: str | None, also: list[str]
                     ) -> tuple[dict[str, list[dict]], dict[str, int]]:
    """The frames `--calibrate` fits on: this run's records of each method, or with `cache`
    (`--calibrate-pool`) every frame of each in that cache; and the primary method's frames of
    each cache in `also` (`--calibrate-also`: evaluations of other sets), with how many each
    gave."""
    pool = records
    if cache is not None:
        pool = {name: [_unclean(dict(r)) for r in _load_cache(cache).values() if r["method"] == name]
                for name in records}
    given: dict[str, int] = {}
    for path in also:
        if not os.path.exists(path):
            raise SystemExit(f"--calibrate-also: no such file {path}")
        extra = [_unclean(dict(r)) for r in _load_cache(path).values() if r["method"] == primary]
        pool = {**pool, primary: pool[primary] + extra}
        given[path] = len(extra)
    return pool, given


def _load_cache(path: str) -> dict[tuple[str, str, str], dict]:
    cache: dict[tuple[str, str, str], dict] = {}
    if not os.path.exists(path):
        return cache
    with open(path) as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut short by an interruption
            cache[(rec["signature"], rec["sequence"], rec["frame_key"])] = rec
    return cache


def _clean(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return _clean(x.item())
    return x


def _unclean(rec: dict) -> dict:
    for k in ("translation_error_m", "rotation_error_deg", "dcre", "confidence"):
        if rec.get(k) is None:
            rec[k] = float("nan") if k != "confidence" else 0.0
    return rec


def frame_record(method_name: str, signature: str, seq, frame_key: str, frame, result: dict) -> dict:
    """Per-frame record: the result plus errors against the ground truth (nan without one)."""
    pose = result.get("world_from_camera")
    gt = frame.world_from_camera
    if gt is not None:
        t_err, r_err = pose_errors(pose, gt)
        d = dcre(pose, gt, frame.depth, frame.intrinsics)
    else:
        t_err = r_err = d = float("nan")
    return {
        "method": method_name, "signature": signature, "scene": seq.scene, "sequence": seq.sequence,
        "frame_key": frame_key, "frame": frame.name,
        "world_from_camera": None if pose is None else np.asarray(pose).tolist(),
        "nan": pose is None, "confidence": float(result.get("confidence") or 0.0),
        "status": result.get("status"), "reason": result.get("reason"), "inliers": int(result.get("inliers") or 0),
        "translation_error_m": t_err, "rotation_error_deg": r_err, "dcre": d,
        "correct": bool(t_err < POSE_T and r_err < POSE_R) if pose is not None else False,
        "timing_ms": {k: round(float(v), 3) for k, v in (result.get("timing_ms") or {}).items()},
        "features": result.get("features"), "feature_names": result.get("feature_names"),
        "icp_fitness": result.get("icp_fitness"),
        "has_ground_truth": gt is not None,
    }


def _below_threshold_as_nan(rec: dict, threshold: float) -> dict:
    """The record as a NaN frame when its pose's confidence is below threshold (the cache keeps
    the pose, so another threshold needs no rerun)."""
    if rec.get("world_from_camera") is None or rec.get("confidence", 0.0) >= threshold:
        return rec
    out = dict(rec)
    out.update(world_from_camera=None, nan=True, correct=False, dcre=float("nan"), reason="low_confidence",
               translation_error_m=float("nan"), rotation_error_deg=float("nan"))
    return out


def _reference_mesh(ds, args: argparse.Namespace, scene: str):
    mesh = ds.reference_mesh(scene)
    if not args.mesh_vertices or args.mesh_vertices == len(mesh.vertices):
        return mesh
    from scenes.resample import resample_mesh

    coarse = resample_mesh(mesh, args.mesh_vertices, cache_key=f"{os.path.abspath(args.data)}:{scene}")
    print(f"scene {scene}: mesh decimated from {len(mesh.vertices)} to {len(coarse.vertices)} vertices",
          file=sys.stderr)
    return coarse


def evaluate(args: argparse.Namespace) -> dict:
    try:
        from scenes import open_dataset
    except ImportError as exc:
        raise SystemExit(f"reloc eval needs scenes.open_dataset (the dataset readers): {exc}") from exc
    ds = open_dataset(args.data)
    seqs = ds.sequences(args.split, held_out=args.held_out)
    if not seqs:
        raise SystemExit(f"no sequences in split {args.split!r} (held_out={args.held_out}) of {args.data}")
    methods = _make_methods(args)
    items = _select_frames(ds, seqs, args.stride, args.max_frames)
    coarse = f"-mesh{args.mesh_vertices}" if args.mesh_vertices else ""
    out = args.out or os.path.join("data", "eval",
                                   f"{os.path.basename(os.path.normpath(args.data))}-{args.split}{coarse}.json")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    cache_path = os.path.splitext(out)[0] + ".frames.jsonl"
    cache = {} if args.fresh else _load_cache(cache_path)
    # a decimated mesh is another registration: its frames are cached apart from the stored mesh's
    sigs = {m.name: m.signature() + (f":mesh={args.mesh_vertices}" if args.mesh_vertices else "") for m in methods}
    records: dict[str, list[dict]] = {m.name: [] for m in methods}
    done = sum(1 for seq, key in items if all((sigs[m.name], seq.sequence, key) in cache for m in methods))
    print(f"evaluating {', '.join(sigs)} on {len(items)} frames of {len(seqs)} sequences "
          f"({done} already done, cached in {cache_path})", file=sys.stderr)
    progress = Progress(len(items), "eval", start=done)
    by_scene: dict[str, list[tuple]] = {}
    for seq, key in items:
        by_scene.setdefault(seq.scene, []).append((seq, key))
    t_start = time.monotonic()
    with open(cache_path, "a") as cache_file:
        for scene, scene_items in by_scene.items():
            todo = [(s, k) for s, k in scene_items if any((sigs[m.name], s.sequence, k) not in cache for m in methods)]
            prepared: set[str] = set()
            assets = None
            for seq, key in scene_items:
                missing = [m for m in methods if (sigs[m.name], seq.sequence, key) not in cache]
                if not missing:
                    for m in methods:
                        records[m.name].append(_unclean(dict(cache[(sigs[m.name], seq.sequence, key)])))
                    continue
                frame = ds.load_frame(seq, key)
                if assets is None:
                    t0 = time.perf_counter()
                    assets = SceneAssets.build(scene, _reference_mesh(ds, args, scene), frame.intrinsics)
                    if args.keyframes:
                        assets.keyframes = _keyframes(ds, scene, args.keyframes)
                    print(f"scene {scene}: {len(assets.mesh.vertices)} vertices, {int(assets.static.sum())} static, "
                          f"{len(todo)} frames to do ({time.perf_counter() - t0:.1f} s to load)", file=sys.stderr)
                for m in methods:
                    if (sigs[m.name], seq.sequence, key) in cache:
                        records[m.name].append(_unclean(dict(cache[(sigs[m.name], seq.sequence, key)])))
                        continue
                    if m.name not in prepared:
                        t0 = time.perf_counter()
                        m.prepare(assets)
                        prepared.add(m.name)
                        print(f"  {m.name} prepared for {scene} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
                    rec = frame_record(m.name, sigs[m.name], seq, key, frame, m.localize(frame))
                    cache_file.write(json.dumps(_clean(rec)) + "\n")
                    cache_file.flush()
                    records[m.name].append(rec)
                acc = " ".join(f"{n}={np.mean([r['correct'] for r in rs]):.2f}" for n, rs in records.items() if rs)
                progress.update(extra=acc)
    if args.min_confidence > 0:
        records = {name: [_below_threshold_as_nan(r, args.min_confidence) for r in recs]
                   for name, recs in records.items()}
    summaries = {name: method_summary(recs) for name, recs in records.items()}
    primary = "ours" if "ours" in summaries else methods[0].name
    meta = {"dataset": args.data, "split": args.split, "held_out": args.held_out, "stride": args.stride,
            "min_confidence": args.min_confidence,
            "max_frames": args.max_frames, "sequences": [s.sequence for s in seqs], "signatures": sigs,
            "finished_at": datetime.now(UTC).isoformat(timespec="seconds"),
            "wall_seconds": round(time.monotonic() - t_start, 1)}
    report = build_report(summaries, primary, meta)

    print(table(summaries))
    print(timing_table(summaries))
    flags = [line for line in (flags_line(n, s) for n, s in summaries.items()) if line]
    if flags:
        print("status (threshold of the run's method config):\n" + "\n".join(flags))
    if not any(r.get("has_ground_truth", True) for recs in records.values() for r in recs):
        print("note: these frames have no ground-truth poses (e.g. RIO10's hidden test split): the metrics above "
              "are not measurements; use --submission for the benchmark's server")
    if args.calibrate:
        pool, also = calibration_pool(records, primary, cache_path if args.calibrate_pool else None,
                                      args.calibrate_also)
        report["calibration"] = calibrate(pool, primary, args, cache_path if args.calibrate_pool else None, also)
    with open(out, "w") as f:
        json.dump(_clean(report), f, indent=2)
        f.write("\n")
    print(f"report: {out}")
    if args.plots:
        from tools.eval.plots import write_plots

        paths = write_plots(records, args.plots)
        print("plots: " + ", ".join(paths))
    if args.submission:
        rows = [(r["frame"], None if r["world_from_camera"] is None else np.asarray(r["world_from_camera"]))
                for r in records[primary]]
        n = write_submission(args.submission, rows)
        print(f"submission ({primary}): {args.submission}, {n} lines")
    return report


def calibrate(records: dict[str, list[dict]], primary: str, args: argparse.Namespace,
              pool: str | None = None, also: dict[str, int] | None = None) -> dict:
    """Fit the confidence model on the frames of the first method (primary first) that
    reports confidence features; print and return AUCs (prior, fitted, 2-fold). pool: the
    cache the frames were pooled from (`--calibrate-pool`), whose sequences the model's meta
    then names, since they are not only those of `args.data`; also: the caches of other sets
    whose frames of the primary method are among them (`--calibrate-also`) and how many each
    gave, which the meta names."""
    from core.confidence import fit_model, roc_auc, save_model
    from methods.colour import confidence as colour_confidence
    from methods.paper import confidence as paper_confidence
    from methods.views import confidence as views_confidence

    # each method's feature set, its prior and where its fitted parameters live
    known = {m.FEATURES: m for m in (views_confidence, paper_confidence, colour_confidence)}
    FEATURES = paper_confidence.FEATURES
    order = [primary] + [n for n in records if n != primary]
    name = next((n for n in order if any(r.get("features") for r in records[n])), None)
    if name is None:
        print("calibrate: no method reports confidence features", file=sys.stderr)
        return {"error": "no features"}
    recs = [r for r in records[name] if r.get("features") and r.get("world_from_camera") is not None]
    names = tuple(recs[0].get("feature_names") or FEATURES) if recs else FEATURES
    recs = [r for r in recs if tuple(r.get("feature_names") or FEATURES) == names]
    x = np.array([r["features"] for r in recs], dtype=np.float64)
    y = np.array([r["correct"] for r in recs], dtype=bool)
    if len(np.unique(y)) < 2:
        print(f"calibrate: {name}'s {len(y)} frames with a pose are all {'correct' if y.all() else 'wrong'}; "
              "need both (use harder frames or more outliers)", file=sys.stderr)
        return {"error": "one class", "method": name, "frames": len(y)}
    if names not in known:
        print(f"calibrate: no method has the feature set {list(names)}", file=sys.stderr)
        return {"error": "unknown features"}
    prior_auc = roc_auc(known[names].prior().predict(x), y)
    model = fit_model(x, y, names)
    fitted_auc = roc_auc(model.predict(x), y)
    splits = _two_fold_scores(x, y, names, args.seed, CV_REPEATS, model)
    aucs = [roc_auc(scores, y) for scores in splits]
    cv_auc, repeated = aucs[0], float(np.nanmean(aucs))   # the first split is the seed's single 2-fold
    thresholds = _threshold_table(splits[0], y, np.array([r.get("translation_error_m", np.nan) for r in recs], float))
    # what each feature adds: the repeated 2-fold AUC of the model fitted without it
    without = {}
    for i, f in enumerate(names if len(names) > 1 else ()):
        xi, ni = np.delete(x, i, axis=1), names[:i] + names[i + 1:]
        without[f] = float(np.nanmean([roc_auc(scores, y)
                                       for scores in _two_fold_scores(xi, y, ni, args.seed, CV_REPEATS)]))
    model.meta = {"method": name, "dataset": args.data, "split": args.split, "frames": int(len(y)),
                  "correct": int(y.sum()), "auc_fitted": fitted_auc, "auc_2fold": cv_auc,
                  f"auc_2fold_mean_of_{CV_REPEATS}": repeated, "auc_prior": prior_auc,
                  f"auc_2fold_mean_of_{CV_REPEATS}_without": without, "thresholds_out_of_fold": thresholds,
                  "fitted_at": datetime.now(UTC).isoformat(timespec="seconds")}
    if pool is not None:
        model.meta["pooled_from"] = pool
        model.meta["sequences"] = sorted({str(r.get("sequence")) for r in recs})
    if also:
        model.meta["also"] = also
    path = save_model(model, args.calibration_out or known[names].PATH)
    print(f"calibrated confidence on {len(y)} frames of {name} ({int(y.sum())} correct): AUC prior {prior_auc:.3f}, "
          f"fitted {fitted_auc:.3f}, 2-fold {cv_auc:.3f} (mean of {CV_REPEATS} splits {repeated:.3f}) -> {path}")
    if without:
        print(f"  2-fold AUC (mean of {CV_REPEATS} splits) without one feature: "
              + ", ".join(f"{f} {a:.3f}" for f, a in without.items()))
    print("  status threshold, on out-of-fold confidences (the seed's 2-fold split): answers flagged 'limited'")
    for t in thresholds:
        print(f"    {t['threshold']:.2f}: wrong {t['wrong_flagged']} of {t['wrong']}, off by > {GROSS_M} m "
              f"{t['gross_flagged']} of {t['gross']}, right {t['right_flagged']} of {t['right']}; "
              f"right among 'ok' {t['ok_precision']:.3f}")
    return model.meta


THRESHOLDS = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.97)


def _out_of_fold(x: np.ndarray, y: np.ndarray, names: tuple[str, ...], idx: np.ndarray,
                 everything) -> np.ndarray:
    """Confidences of 2-fold cross-fitting over the permutation idx (a fold with one class
    only is scored by the model `everything` fitted on all frames)."""
    from core.confidence import fit_model

    halves, scores = (idx[: len(y) // 2], idx[len(y) // 2:]), np.zeros(len(y))
    for a, b in (halves, halves[::-1]):
        try:
            scores[b] = fit_model(x[a], y[a], names).predict(x[b])
        except ValueError:
            scores[b] = everything.predict(x[b])
    return scores


def _threshold_table(scores: np.ndarray, y: np.ndarray, t_err: np.ndarray) -> list[dict]:
    """For each status threshold: how many wrong, grossly wrong and right answers (y, and the
    translation errors t_err) the out-of-fold confidences `scores` would flag 'limited'."""
    gross = ~y & (np.nan_to_num(t_err, nan=np.inf) > GROSS_M)
    out = []
    for t in THRESHOLDS:
        low = scores < t
        ok = int((~low).sum())
        out.append({"threshold": t, "wrong": int((~y).sum()), "wrong_flagged": int((low & ~y).sum()),
                    "gross": int(gross.sum()), "gross_flagged": int((low & gross).sum()), "right": int(y.sum()),
                    "right_flagged": int((low & y).sum()),
                    "ok_precision": float((~low & y).sum() / ok) if ok else float("nan")})
    return out


CV_REPEATS = 20


def _two_fold_scores(x: np.ndarray, y: np.ndarray, names: tuple[str, ...], seed: int, repeats: int,
                     everything=None) -> list[np.ndarray]:
    """Out-of-fold confidences, 2 folds, for each of `repeats` random splits of the seed (with
    a handful of wrong poses one split is noisy: average their AUCs). A fold with one class
    only is scored by `everything`, the model fitted on all frames (fitted here when not given)."""
    from core.confidence import fit_model

    everything = everything if everything is not None else fit_model(x, y, names)
    rng = np.random.default_rng(seed)
    return [_out_of_fold(x, y, names, rng.permutation(len(y)), everything) for _ in range(repeats)]


def run(args: argparse.Namespace) -> int:
    from tools.bench.solver import single_threaded_blas

    single_threaded_blas()
    evaluate(args)
    return 0
