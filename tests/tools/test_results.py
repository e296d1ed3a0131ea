"""`reloc results` writes docs/results.md from its steps' outputs, each table with its commands."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tools.results import Step, full_plan, page


def test_page_has_a_row_per_method_and_the_command_beside_it(tmp_path):
    out = tmp_path / "eval-heldout.json"
    summary = {"pose_5cm_5deg": 0.9875, "median_translation_m": 0.0089, "median_rotation_deg": 0.27,
               "median_seconds_per_frame": 0.031, "frames": 80,
               "flags": {"right_ok": 74, "right_limited": 5, "wrong_ok": 1, "wrong_limited": 0},
               "precision_coverage_auc": 0.9931}
    out.write_text(json.dumps({"methods": {"ours": summary, "paper": {**summary, "pose_5cm_5deg": 0.0}}}))
    step = Step("eval-heldout", ["eval", "data/heldout", "--out", str(out)], str(out))
    text = page([step], "2 cores")
    assert ("| ours | **0.988** | 0.9 cm, 0.27 deg | 0 of 1 wrong, 5 of 79 right; wrong but `ok`: 1 "
            "(1.2 % of the frames); precision-coverage AUC 0.993 |") in text
    assert "| paper | **0.000** |" in text
    assert f"reloc eval data/heldout --out {out}" in text


def test_a_step_without_output_leaves_no_table(tmp_path):
    steps = full_plan(str(tmp_path / "work"), str(tmp_path / "data"))
    text = page(steps, "2 cores")
    assert "| data | method |" not in text and "## Speed" not in text
    assert "reloc synth --out" in text   # the data recipes are always written


@pytest.mark.slow
def test_quick_plan_runs_end_to_end_and_resumes(tmp_path):
    args = [sys.executable, "-m", "service.cli", "results", "--quick", "--work", str(tmp_path / "w"),
            "--data", str(tmp_path / "d"), "--out", str(tmp_path / "results.md")]
    subprocess.run(args, check=True, capture_output=True, timeout=300)
    text = (tmp_path / "results.md").read_text()
    assert "| tiny synthetic set | ours |" in text
    again = subprocess.run(args, check=True, capture_output=True, text=True, timeout=120)
    assert "$ reloc" not in again.stderr   # every step's output was there: nothing ran again


def test_a_page_keeps_the_earlier_rows_of_steps_whose_output_is_gone(tmp_path):
    """Two accuracy steps of neighbouring labels and a speed step: the page written with only
    one accuracy output, keeping the earlier page, has the other's rows and the speed row as
    they were, and says which steps they are."""
    from tools.results import Kept

    summary = {"pose_5cm_5deg": 0.5, "median_translation_m": 0.02, "median_rotation_deg": 1.0,
               "median_seconds_per_frame": 0.05, "frames": 10,
               "flags": {"right_ok": 5, "right_limited": 0, "wrong_ok": 5, "wrong_limited": 0}}
    a, b, t = tmp_path / "eval-heldout.json", tmp_path / "eval-envelope.json", tmp_path / "bench-track.json"
    a.write_text(json.dumps({"methods": {"ours": summary}}))
    b.write_text(json.dumps({"methods": {"ours": {**summary, "pose_5cm_5deg": 0.25},
                                         "hybrid": {**summary, "pose_5cm_5deg": 0.375}}}))
    ms = {"median": 20.0, "p95": 30.0}
    t.write_text(json.dumps({"global": {"ms": ms, "pose_5cm_5deg": 0.9}, "wrong_prior": {"answers_changed": 0},
                             "tracked": {"ms": ms, "pose_5cm_5deg": 0.9, "from_prior": 0.5, "ms_from_prior": ms},
                             "scene": {"frames": 60}, "step": {"m": 0.1, "deg": 4.0}}))
    steps = [Step("eval-heldout", ["eval", "data/heldout", "--out", str(a)], str(a)),
             Step("eval-envelope", ["eval", "data/envelope", "--out", str(b)], str(b)),
             Step("bench-track", ["bench", "track", "--out", str(t)], str(t))]
    first = page(steps, "2 cores")
    assert "| ours | **0.250** |" in first and "| hybrid | **0.375** |" in first and "median 20.0 ms" in first
    b.unlink()
    t.unlink()
    a.write_text(json.dumps({"methods": {"ours": {**summary, "pose_5cm_5deg": 0.625}}}))
    kept = Kept.of_page(first)
    again = page(steps, "2 cores", kept=kept)
    assert "| ours | **0.625** |" in again and "| ours | **0.500** |" not in again
    assert "| ours | **0.250** |" in again and "| hybrid | **0.375** |" in again and "median 20.0 ms" in again
    assert f"reloc eval data/envelope --out {b}" in again
    assert kept.used == ["eval-envelope", "bench-track"]
    assert "The rows of eval-envelope, bench-track are those of the page this one replaced" in again
    # without the earlier page the missing steps leave nothing
    alone = page(steps, "2 cores")
    assert "0.250" not in alone and "median 20.0 ms" not in alone
