from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from service.cli import main

REPO_ROOT = Path(__file__).resolve().parents[3]
SAMPLE = REPO_ROOT / "scenes" / "sample"


@pytest.mark.slow

def test_bench_quantize_measures_both_encoders(tmp_path, capsys):
    """The int8 probe quantises both encoders into a temporary folder, times them against the
    float32 files and reports per-level errors and the level-0 overlap; models/ is untouched."""
    model_dir = REPO_ROOT / "models" / "gatsloc-cpu"
    before = {p.name: p.stat().st_mtime_ns for p in model_dir.iterdir()}
    out = tmp_path / "quantize.json"
    assert main(["bench", "quantize", "--data", str(SAMPLE), "--vertices", "0", "--calib-frames", "4",
                 "--frames", "3", "--runs", "1", "--out", str(out)]) == 0
    fig = json.loads(out.read_text())
    assert fig["image"]["fp32"]["n"] == 3 and fig["image"]["int8"]["n"] == 3
    assert len(fig["image_level_error"]) == 7 and len(fig["mesh_level_error"]) == 7
    for errors in (fig["image_level_error"], fig["mesh_level_error"]):
        medians = [e["median"] for e in errors]
        assert all(math.isfinite(m) and m > 0.0 for m in medians), medians   # int8 is not float32
        # and not noise either, at its best level. A level's median can pass 1.0 (the mesh encoder's level 0
        # can, on the sample scene), so no bound holds for every level.
        assert min(medians) < 0.5, medians
    assert fig["image_int8_speedup"] > 0 and fig["mesh_int8_speedup"] > 0
    assert 0.0 <= fig["level0_kept_jaccard"]["median"] <= 1.0
    assert fig["file_mb"]["image_int8"] < fig["file_mb"]["image_fp32"]   # int8 weights are smaller
    assert {p.name: p.stat().st_mtime_ns for p in model_dir.iterdir()} == before
    assert "int8 against float32" in capsys.readouterr().out
