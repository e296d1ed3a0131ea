"""Tiny `reloc bench http` against servers it starts itself (1 worker: memory store; 2: Redis)."""
from __future__ import annotations

import json

import pytest

from service.cli import main


@pytest.mark.slow
@pytest.mark.usefixtures("mesh_cache")
@pytest.mark.redis
def test_bench_http_one_and_two_workers(model_root, redis_url, tmp_path, capsys):
    out = tmp_path / "http.json"
    assert main(["bench", "http", "--data", "scenes/sample", "--vertices", "3000", "--models-dir", str(model_root),
                 "--workers", "1,2", "--concurrency", "1,2", "--requests", "3", "--frames", "2",
                 "--redis-url", redis_url, "--preset", "sparse", "--out", str(out)]) == 0
    f = json.loads(out.read_text())
    # the servers ran the method flags' deployment, not the shell's RELOC_* variables
    assert f["methods"] == ["views"] and f["presets"] == {"views": "sparse"}
    runs = {(r["workers"], r["concurrency"]): r for r in f["runs"]}
    assert set(runs) == {(1, 1), (1, 2), (2, 1), (2, 2)}
    for r in runs.values():
        assert r["errors"] == {} and sum(r["statuses"].values()) == 3
        lat = r["latency_ms"]
        assert lat["n"] == 3 and lat["p99"] >= lat["p95"] >= lat["median"] > 0
        assert r["requests_per_s"] > 0
    assert f["encoder_alone_ms"]["median"] > 0
    assert "HTTP end to end" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.usefixtures("mesh_cache")
def test_bench_http_runs_the_locust_acceptance_run(model_root, tmp_path, capsys):
    out = tmp_path / "locust.json"
    assert main(["bench", "http", "--data", "scenes/sample", "--vertices", "3000", "--models-dir", str(model_root),
                 "--workers", "1", "--concurrency", "1", "--requests", "0", "--frames", "2", "--locust", "5",
                 "--locust-users", "2", "--locust-p95-ms", "60000", "--locust-reregister-s", "2",
                 "--preset", "sparse", "--out", str(out)]) == 0
    runs = json.loads(out.read_text())["runs"]
    assert len(runs) == 1 and runs[0]["locust_exit_code"] == 0
    s = runs[0]["locust"]
    assert s["localize_requests"] > 0 and s["total_failures"] == 0 and s["reregistrations"] >= 1
    assert "acceptance locust" in capsys.readouterr().out
