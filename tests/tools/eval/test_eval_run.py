from __future__ import annotations

import argparse
import json

import pytest
from eval_fixtures import TinyDataset

import scenes
from tools.eval import run as eval_run
from tools.eval.methods import OracleMethod


@pytest.fixture(scope="module")
def dataset():
    return TinyDataset(n_frames=6)


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    eval_run.add_arguments(p)
    return p.parse_args(argv)


@pytest.mark.slow
def test_eval_oracle_and_fpfh_report_plots_submission_resume(dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(scenes, "open_dataset", lambda _path: dataset, raising=False)
    out = tmp_path / "report.json"
    argv = ["tiny", "--split", "test", "--held-out", "--methods", "oracle", "fpfh", "--max-frames", "3",
            "--oracle-noise", "0.01",
            "--oracle-outliers", "0.5", "--out", str(out), "--plots", str(tmp_path / "plots"),
            "--submission", str(tmp_path / "sub.txt")]
    report = eval_run.evaluate(parse(argv))
    for key in ("frames", "pose_5cm_5deg", "dcre_05", "dcre_15", "outlier_05", "nan", "score",
                "median_translation_m", "median_rotation_deg"):
        assert key in report
    assert report["primary_method"] == "oracle" and report["frames"] == 3
    assert report["pose_5cm_5deg"] == 1.0 and report["dcre_05"] == 1.0 and report["score"] == 2.0
    assert set(report["methods"]) == {"oracle", "fpfh"}
    assert 0.0 <= report["methods"]["fpfh"]["pose_5cm_5deg"] <= 1.0
    stored = json.loads(out.read_text())
    assert stored["methods"]["oracle"]["frames"] == 3
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "cdf_rotation.png", "cdf_translation.png", "confidence_vs_error.png"]
    lines = (tmp_path / "sub.txt").read_text().splitlines()
    assert len(lines) == 3 and lines[0].startswith("seq01_02/frame-000000 ")
    cached = (tmp_path / "report.frames.jsonl").read_text().splitlines()
    assert len(cached) == 6

    # Resuming: every frame is cached, so no method runs again and the figures are the same.
    monkeypatch.setattr(OracleMethod, "localize", lambda *_a, **_k: pytest.fail("should come from the cache"))
    again = eval_run.evaluate(parse(argv))
    assert again["pose_5cm_5deg"] == report["pose_5cm_5deg"]
    assert again["methods"]["fpfh"]["pose_5cm_5deg"] == report["methods"]["fpfh"]["pose_5cm_5deg"]


def test_eval_without_model_runs_ours_and_skips_paper_unless_asked(dataset, tmp_path, monkeypatch):
    """'ours' (the views method) reads no network and runs without a model; 'paper' needs one."""
    monkeypatch.setattr(scenes, "open_dataset", lambda _path: dataset, raising=False)
    args = parse(["tiny", "--oracle", "--max-frames", "2", "--models-root", str(tmp_path / "none"),
                  "--preset", "sparse", "--out", str(tmp_path / "r.json")])
    report = eval_run.evaluate(args)
    assert list(report["methods"]) == ["ours", "oracle"] and report["frames"] == 2
    assert report["primary_method"] == "ours"
    with pytest.raises(RuntimeError, match="not installed"):
        eval_run.evaluate(parse(["tiny", "--methods", "paper", "--models-root", str(tmp_path / "none"),
                                 "--out", str(tmp_path / "r2.json")]))


def test_nan_frames_count_in_every_fraction(dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(scenes, "open_dataset", lambda _path: dataset, raising=False)
    original = OracleMethod.localize

    def every_other_fails(self, frame):
        if frame.name.endswith(("1", "3", "5")):
            return {"world_from_camera": None, "confidence": 0.0, "reason": "low_inliers", "inliers": 0}
        return original(self, frame)

    monkeypatch.setattr(OracleMethod, "localize", every_other_fails)
    report = eval_run.evaluate(parse(["tiny", "--methods", "oracle", "--out", str(tmp_path / "r.json")]))
    assert report["nan"] == pytest.approx(0.5)
    assert report["pose_5cm_5deg"] == pytest.approx(0.5)
    assert report["score"] == pytest.approx(1.5)


def test_min_confidence_turns_unsure_poses_into_nan(dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(scenes, "open_dataset", lambda _path: dataset, raising=False)
    original = OracleMethod.localize

    def unsure_on_odd_frames(self, frame):
        out = original(self, frame)
        if frame.name.endswith(("1", "3", "5")):
            out["confidence"] = 0.1
        return out

    monkeypatch.setattr(OracleMethod, "localize", unsure_on_odd_frames)
    base = ["tiny", "--methods", "oracle", "--out", str(tmp_path / "r.json")]
    assert eval_run.evaluate(parse(base))["nan"] == 0.0
    report = eval_run.evaluate(parse(base + ["--min-confidence", "0.5"]))
    assert report["nan"] == pytest.approx(0.5) and report["pose_5cm_5deg"] == pytest.approx(0.5)


def test_mesh_vertices_registers_a_decimated_mesh_cached_apart(dataset, tmp_path, monkeypatch):
    """--mesh-vertices N: every method sees the scene's mesh decimated to about N vertices, and
    those frames are cached under other signatures than the stored mesh's."""
    monkeypatch.setattr(scenes, "open_dataset", lambda _path: dataset, raising=False)
    from scenes import resample

    monkeypatch.setattr(resample, "cache_dir", lambda: tmp_path / "meshes")
    seen: list[int] = []
    original = OracleMethod.prepare

    def prepare(self, assets):
        seen.append(len(assets.mesh.vertices))
        return original(self, assets)

    monkeypatch.setattr(OracleMethod, "prepare", prepare)
    out = tmp_path / "r.json"
    full = len(dataset.reference_mesh("seq01").vertices)
    target = full // 3
    base = ["tiny", "--methods", "oracle", "--max-frames", "2", "--out", str(out)]
    eval_run.evaluate(parse(base))
    report = eval_run.evaluate(parse(base + ["--mesh-vertices", str(target)]))
    assert seen[0] == full and abs(seen[1] - target) <= 0.05 * target
    assert report["frames"] == 2
    signatures = {json.loads(line)["signature"] for line in (tmp_path / "r.frames.jsonl").read_text().splitlines()}
    assert len(signatures) == 2 and any(s.endswith(f":mesh={target}") for s in signatures)
    assert list((tmp_path / "meshes").glob("mesh-*.npz"))   # the decimation is cached for the next run


def test_paper_signature_follows_the_weights_not_the_model_card(tmp_path):
    """Cached frames of a method that reads the networks are reused across edits of the model
    card, never across retrained weights; 'ours' (views) reads no weights at all."""
    import os
    import shutil

    from tools.eval.methods import OursMethod

    root = tmp_path / "models"
    shutil.copytree("models/gatsloc-cpu", root / "gatsloc-cpu")
    model = root / "gatsloc-cpu"
    before = OursMethod(models_root=str(root), pipeline="paper").signature()
    views = OursMethod(models_root=str(root)).signature()
    (model / "MODEL_CARD.md").write_text("edited\n")
    assert OursMethod(models_root=str(root), pipeline="paper").signature() == before
    heads = model / "heads.npz"
    os.utime(heads, (heads.stat().st_atime, heads.stat().st_mtime + 10))
    assert OursMethod(models_root=str(root), pipeline="paper").signature() != before
    assert OursMethod(models_root=str(root)).signature() == views
