"""Tiny `reloc bench scenes`: scenes in Redis, a bounded cache per worker; hit vs miss."""
from __future__ import annotations

import json

import pytest

from service.cli import main


@pytest.mark.slow
@pytest.mark.usefixtures("mesh_cache")
@pytest.mark.redis
def test_bench_scenes_hit_and_miss(model_root, redis_url, tmp_path, capsys):
    out = tmp_path / "scenes.json"
    assert main(["bench", "scenes", "--data", "scenes/sample", "--vertices", "3000", "--models-dir", str(model_root),
                 "--scenes", "4", "--cache", "1", "--workers", "2", "--requests", "4", "--frames", "2",
                 "--redis-url", redis_url, "--preset", "sparse", "--out", str(out)]) == 0
    f = json.loads(out.read_text())
    assert set(f["phases"]) == {"hit", "miss", "spread"}
    # the records are what a PUT to these workers stores: the default method's artifacts only
    assert f["methods"] == ["views"] and f["presets"] == {"views": "sparse"}
    assert set(f["record_artifacts_mb"]) == {"views"}
    for p in f["phases"].values():
        assert p["errors"] == {} and p["latency_ms"]["n"] == 4
    # warmed until no worker misses a hot scene; then the hit phase hits and the miss phase misses
    assert f["warm_passes"] >= 6 and f["phases"]["hit"]["cache_misses"] == 0
    assert f["phases"]["miss"]["cache_misses"] == 4
    # a miss fetches and prepares the scene; a hit does not
    assert f["phases"]["miss"]["server_scene_ms"]["median"] > f["phases"]["hit"]["server_scene_ms"]["median"]
    assert "cache miss costs" in capsys.readouterr().out
    import redis as redis_lib

    assert not list(redis_lib.Redis.from_url(redis_url).scan_iter(match="reloc-bench-*", count=1000))
