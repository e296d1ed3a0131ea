from __future__ import annotations

import json

from service.cli import main


def test_bench_solver_runs_and_reports(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "solver", "--runs", "3", "--warmup", "1", "--correspondences", "1000",
                 "--out", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["runs"] == 3 and figures["correspondences"] == 1000
    assert figures["pose_5cm_5deg"] == 1.0
    assert figures["median_total_ms"] > 0
    assert "solver + ICP: median" in capsys.readouterr().out
