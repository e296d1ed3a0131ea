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
               "flags": {"right_ok": 74, "right_limited": 5, "wrong_ok": 1, "wrong_limited": 0}}
    out.write_text(json.dumps({"methods": {"ours": summary, "paper": {**summary, "pose_5cm_5deg": 0.0}}}))
    step = Step("eval-heldout", ["eval", "data/heldout", "--out", str(out)], str(out))
    text = page([step], "2 cores")
    assert "| ours | **0.988** | 0.9 cm, 0.27 deg | 0 of 1 wrong, 5 of 79 right; wrong but `ok`: 1 |" in text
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
