"""`reloc eval --calibrate` and the status report: the confidence fit, the threshold table and
the counts of what the status flagged."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from methods.views.confidence import FEATURES as VIEW_FEATURES
from tools.eval.report import GROSS_M, flag_counts, flags_line
from tools.eval.run import THRESHOLDS, _threshold_table, _two_fold_scores, calibrate, calibration_pool


def _records(n: int = 400, seed: int = 0) -> list[dict]:
    """Frames whose fitness tells right from wrong (noisily); a third of the wrong ones are far off."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        correct = bool(rng.random() > 0.2)
        feats = rng.uniform(0.2, 0.8, len(VIEW_FEATURES))
        feats[0] = rng.normal(0.9 if correct else 0.5, 0.12)
        t = 0.01 if correct else (2.0 if i % 3 == 0 else 0.08)
        out.append({"features": feats.tolist(), "feature_names": list(VIEW_FEATURES), "correct": correct,
                    "world_from_camera": np.eye(4).tolist(), "translation_error_m": t,
                    "status": "ok", "has_ground_truth": True})
    return out


def test_flag_counts_split_right_wrong_and_gross_by_status():
    recs = [{"world_from_camera": 1, "correct": True, "status": "ok", "translation_error_m": 0.01},
            {"world_from_camera": 1, "correct": True, "status": "limited", "translation_error_m": 0.02},
            {"world_from_camera": 1, "correct": False, "status": "ok", "translation_error_m": 0.07},
            {"world_from_camera": 1, "correct": False, "status": "limited", "translation_error_m": GROSS_M + 1},
            {"world_from_camera": None, "correct": False, "status": "failed", "translation_error_m": None},
            {"world_from_camera": 1, "correct": False, "status": "ok", "has_ground_truth": False}]
    f = flag_counts(recs)
    assert f == {"right_ok": 1, "right_limited": 1, "wrong_ok": 1, "wrong_limited": 1, "gross_ok": 0,
                 "gross_limited": 1}
    line = flags_line("ours", {"flags": f, "confidence_auc": 0.75})
    assert "1 of 2 wrong answers (1 of 1 off by more than" in line and "1 of 2 right ones" in line


def test_threshold_table_flags_more_as_the_threshold_rises():
    recs = _records()
    x = np.array([r["features"] for r in recs])
    y = np.array([r["correct"] for r in recs])
    t = np.array([r["translation_error_m"] for r in recs])
    table = _threshold_table(_two_fold_scores(x, y, VIEW_FEATURES, seed=0, repeats=1)[0], y, t)
    assert [row["threshold"] for row in table] == list(THRESHOLDS)
    for key in ("wrong_flagged", "gross_flagged", "right_flagged"):
        counts = [row[key] for row in table]
        assert counts == sorted(counts)
    assert table[0]["wrong"] == int((~y).sum()) and table[0]["gross"] == int(((~y) & (t > GROSS_M)).sum())
    # the fitness separates the classes: most wrong answers fall below 0.5, few right ones do
    assert table[0]["wrong_flagged"] > 0.6 * table[0]["wrong"]
    assert table[0]["right_flagged"] < 0.1 * table[0]["right"]
    assert 0.8 < table[-1]["ok_precision"] <= 1.0


def test_calibrate_writes_the_model_and_reports_thresholds(tmp_path, capsys):
    out = tmp_path / "views.json"
    args = argparse.Namespace(data="synthetic", split="val", seed=0, calibration_out=str(out))
    meta = calibrate({"ours": _records()}, "ours", args)
    stored = json.loads(out.read_text())
    assert stored["features"] == list(VIEW_FEATURES) and stored["meta"]["frames"] == 400
    assert stored["weights"][0] > 1.0                      # fitness is what tells them apart
    assert meta["auc_fitted"] > 0.85 and len(meta["thresholds_out_of_fold"]) == len(THRESHOLDS)
    printed = capsys.readouterr().out
    assert "status threshold, on out-of-fold confidences" in printed and "0.80: wrong" in printed


def test_a_pooled_fit_names_its_cache_and_sequences(tmp_path):
    """--calibrate-pool fits on frames of other runs too: the model's meta says where from."""
    out = tmp_path / "views.json"
    args = argparse.Namespace(data="kitchen", split="train", seed=0, calibration_out=str(out))
    recs = _records()
    for i, r in enumerate(recs):
        r["sequence"] = "calib_val" if i % 2 else "kitchen_train"
    calibrate({"ours": recs}, "ours", args, "data/results/pool.frames.jsonl")
    meta = json.loads(out.read_text())["meta"]
    assert meta["pooled_from"] == "data/results/pool.frames.jsonl"
    assert meta["sequences"] == ["calib_val", "kitchen_train"]
    calibrate({"ours": recs}, "ours", args)
    assert "pooled_from" not in json.loads(out.read_text())["meta"]


def test_frames_of_other_sets_join_the_fit(tmp_path):
    """--calibrate-also adds the primary method's cached frames of other evaluations (another
    look, real frames), sequences named alike or not; the meta counts what each gave."""
    recs = _records(200, seed=1)
    other = _records(100, seed=2)
    stark = tmp_path / "stark.frames.jsonl"
    with stark.open("w") as f:
        for i, r in enumerate(other):   # the same sequence and frame names as this run's: kept apart
            f.write(json.dumps({**r, "method": "ours" if i % 4 else "gatsloc", "signature": "ours:x",
                                "sequence": "seq01_02", "frame_key": f"seq01_02/frame-{i:06d}"}) + "\n")
    pool, given = calibration_pool({"ours": recs}, "ours", None, [str(stark)])
    assert given == {str(stark): 75} and len(pool["ours"]) == 275
    out = tmp_path / "views.json"
    args = argparse.Namespace(data="calib", split="val", seed=0, calibration_out=str(out))
    calibrate(pool, "ours", args, None, given)
    meta = json.loads(out.read_text())["meta"]
    assert meta["frames"] == 275 and meta["also"] == {str(stark): 75}
    with pytest.raises(SystemExit, match="no such file"):
        calibration_pool({"ours": recs}, "ours", None, [str(tmp_path / "missing.jsonl")])
