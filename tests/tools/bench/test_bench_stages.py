"""Tiny `reloc bench stages` on the sample scene with the random model: structure, not timing."""
from __future__ import annotations

import json

import pytest

from service.cli import main

PAPER_STAGES = ("scene", "decode", "preprocess", "encode", "route", "correspond", "solve_pose", "serialise",
                "route.level0", "route.level6")
VIEW_STAGES = ("scene", "decode", "thumbnail", "retrieve", "verify", "refine", "confidence", "serialise")


# the views method with its sparse view index: registration in a fraction of the default's time
@pytest.mark.slow
@pytest.mark.usefixtures("mesh_cache")
@pytest.mark.parametrize("method,preset,expected", [("paper", "", PAPER_STAGES), ("views", "sparse", VIEW_STAGES)])
def test_bench_stages_reports_every_stage(model_root, tmp_path, capsys, method, preset, expected):
    out = tmp_path / "stages.json"
    assert main(["bench", "stages", "--data", "scenes/sample", "--vertices", "3000", "--models-dir", str(model_root),
                 "--frames", "3", "--warmup", "1", "--fpfh-runs", "1", "--threads", "1", "--method", method,
                 "--preset", preset,
                 "--out", str(out)]) == 0
    f = json.loads(out.read_text())
    assert f["machine"]["cores"] >= 1 and f["machine"]["cpu_model"] and f["method"] == method
    assert f["presets"][method] == (preset or "default")
    assert abs(f["scene"]["vertices"] - 3000) <= 0.05 * 3000 and f["scene"]["frame_size"] == [640, 480]
    stages = f["stages_ms"]
    for name in expected:
        assert stages[name]["n"] == 3 and stages[name]["median"] >= 0, name
    assert f["total_ms"]["n"] == 3 and f["total_ms"]["p95"] >= f["total_ms"]["median"] > 0
    # the stages add up to no more than the whole
    parts = sum(stages[k]["median"] for k in stages if "." not in k)
    assert parts <= 1.5 * f["total_ms"]["max"]
    if method == "paper":
        assert 0 < f["encoder_share_of_medians"] < 1
    else:
        assert f["encoder_share_of_medians"] == 0
    assert f["encoder_alone_ms"]["n"] >= 3 and f["fpfh_ms"]["n"] == 1
    assert sum(f["statuses"].values()) == 3
    # the overhead is the decode and its kin, no more than the whole and no less than the decode
    assert f["overhead_ms"]["n"] == 3 and stages["decode"]["min"] <= f["overhead_ms"]["max"] <= f["total_ms"]["max"]
    assert 0 < f["overhead_share_median"] < 1
    printed = capsys.readouterr().out
    assert "image-encoder share" in printed and "x encoder alone" in printed and "overhead (" in printed


def test_routing_timer_restores_the_routing_functions(model_root):
    from methods.base import DEFAULT_MODEL
    from methods.paper import routing
    from methods.paper.encoders import ModelBundle
    from tools.bench.stages import RoutingTimer

    bundle = ModelBundle.load(str(model_root / DEFAULT_MODEL), threads=1)
    before = (routing._descend, routing.in_image_probability, bundle.heads.confidence)
    with RoutingTimer().installed(bundle):
        assert routing._descend is not before[0]
    assert routing._descend is before[0] and routing.in_image_probability is before[1]
    assert bundle.heads.confidence == before[2]


def test_route_chunk_reaches_every_method_that_routes(model_root):
    """--route-chunk sets RoutingConfig.chunk of 'paper'."""
    import argparse

    from methods.base import DEFAULT_MODEL
    from methods.paper.encoders import ModelBundle
    from tools.bench import stages

    parser = argparse.ArgumentParser()
    stages.add_arguments(parser)
    args = parser.parse_args(["--models-dir", str(model_root), "--method", "paper", "--route-chunk", "512"])
    bundle = ModelBundle.load(str(model_root / DEFAULT_MODEL), threads=1)
    runtime = stages._runtime(bundle, args)
    try:
        assert list(runtime.methods) == ["paper"]
        assert runtime.methods["paper"].config.routing.chunk == 512
    finally:
        runtime.close()
