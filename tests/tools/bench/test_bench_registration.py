"""Tiny `reloc bench registration`: one small size, structure of the figures."""
from __future__ import annotations

import json

import pytest

from service.cli import main


@pytest.mark.slow
@pytest.mark.usefixtures("mesh_cache")
@pytest.mark.parametrize("methods,sizes", [("views,paper", [2000, 4000]), ("", [2000])])
def test_bench_registration_reports_time_and_memory(model_root, tmp_path, capsys, methods, sizes):
    out = tmp_path / "registration.json"
    assert main(["bench", "registration", "--data", "scenes/sample", "--sizes", ",".join(map(str, sizes)),
                 "--models-dir", str(model_root), "--threads", "1", "--methods", methods, "--preset", "sparse",
                 "--out", str(out)]) == 0
    f = json.loads(out.read_text())
    paper = "paper" in methods
    assert f["machine"]["cores"] >= 1 and f["methods"] == (["views", "paper"] if paper else ["views"])
    assert f["presets"] == ({"views": "sparse", "paper": "default"} if paper else {"views": "sparse"})
    assert [s["requested_vertices"] for s in f["sizes"]] == sizes
    for s in f["sizes"]:
        assert abs(s["vertices"] - s["requested_vertices"]) <= 0.05 * s["requested_vertices"]
        assert s["total_ms"] >= s["prepare_ms"] > 0 and s["parse_ms"] > 0
        assert {"normals", "views", "icp_grid"} <= set(s["steps_ms"])
        # the default method reads no network: only a deployment that runs 'paper' embeds the mesh
        assert ("mesh_encoder" in s["steps_ms"]) == paper and ("neighbours" in s["steps_ms"]) == paper
        assert set(s["artifacts_mb"]) == set(f["methods"])
        assert s["views"] > 1000 and 0 < s["view_index_mb"] < s["record_arrays_mb"]
        assert s["record_arrays_mb"] > 0 and s["rss_peak_mb"] >= 0
        assert s["fpfh_prepare_ms"] > 0
    # a worker holds the arrays of the record: the per-vertex ones grow with the mesh, the view
    # index and the nearest-point tables (sized by the room) do not
    per_vertex = [s["record_arrays_mb"] - s["view_index_mb"] - s["icp_grids_packed_mb"] for s in f["sizes"]]
    assert len(per_vertex) == 1 or per_vertex[1] > 1.5 * per_vertex[0]
    assert "registration per scene" in capsys.readouterr().out
