"""Tiny `reloc bench jobs`: localisation with and without a registration worker beside the API."""
from __future__ import annotations

import json
import math

import pytest

from service.cli import main
from tools.bench import jobs


@pytest.mark.slow
@pytest.mark.usefixtures("mesh_cache")
@pytest.mark.redis
def test_bench_jobs_idle_and_registering(model_root, redis_url, tmp_path, capsys):
    out = tmp_path / "jobs.json"
    # the p95 target is the benchmark's own verdict, not this test's: it is set out of reach here
    assert main(["bench", "jobs", "--data", "scenes/sample", "--vertices", "3000", "--models-dir", str(model_root),
                 "--requests", "4", "--frames", "2", "--redis-url", redis_url, "--preset", "sparse",
                 "--max-p95-rise", "1e9", "--log", str(tmp_path / "serve.log"), "--out", str(out)]) == 0
    f = json.loads(out.read_text())
    assert f["methods"] == ["views"] and f["presets"] == {"views": "sparse"}
    assert f["api_workers"] == 2 and f["concurrency"] == 4 and f["worker_niceness_observed"] == 10
    assert set(f["phases"]) == {"idle", "registering"}
    for p in f["phases"].values():
        assert p["errors"] == {} and p["latency_ms"]["n"] >= 4 and p["requests_per_s"] > 0
    reg = f["phases"]["registering"]
    assert reg["registrations_completed"] >= 1 and reg["registrations_failed"] == 0
    assert reg["registration_run_s_mean"] > 0 and 0 < reg["registration_busy_fraction"] <= 1
    # one registration at a time: each PUT came after the previous job was seen ended
    runs = reg["registrations"]
    assert all(b["submitted"] >= a["seen_ended"] for a, b in zip(runs, runs[1:], strict=False))
    ratio = reg["latency_ms"]["p95"] / f["phases"]["idle"]["latency_ms"]["p95"]
    assert math.isclose(f["p95_ratio"], ratio) and f["pass"] and f["failures"] == []
    assert "p95 while registering / idle" in capsys.readouterr().out
    import redis as redis_lib

    # the run's keys are gone: the store's, RQ's queues and jobs, the worker's record
    r = redis_lib.Redis.from_url(redis_url)
    assert f["redis_prefix"].startswith("reloc-bench-")
    assert not list(r.scan_iter(match=f"{f['redis_prefix']}*", count=1000))
    assert not list(r.scan_iter(match=f"rq:*{f['redis_prefix']}*", count=1000))
    assert not any(r.exists(f"rq:job:{j['job_id']}", f"rq:results:{j['job_id']}") for j in runs)
    assert not r.exists(f"rq:worker:{f['worker_name']}")


def _phase(p95: float, errors: dict | None = None) -> dict:
    return {"latency_ms": {"p95": p95}, "errors": errors or {}}


def _figures(idle_p95: float, reg_p95: float, completed: int = 1, failed: int = 0, errors: dict | None = None):
    reg = {**_phase(reg_p95, errors), "registrations_completed": completed, "registrations_failed": failed,
           "registration_error": None}
    return {"phases": {"idle": _phase(idle_p95), "registering": reg}, "max_p95_rise": 0.5, "min_registrations": 1}


@pytest.mark.parametrize(("figures", "passed", "why"), [
    (_figures(100.0, 150.0), True, None),
    (_figures(100.0, 151.0), False, "p95 rose 1.51x"),
    (_figures(100.0, 120.0, completed=0), False, "0 registration(s) ended"),
    (_figures(100.0, 120.0, failed=1), False, "registrations failed"),
    (_figures(100.0, 120.0, errors={"http_503": 2}), False, "requests failed"),
    (_figures(float("nan"), 120.0), False, "p95 rose nan"),
])
def test_verdict(figures, passed, why):
    jobs._judge(figures)
    assert figures["pass"] is passed
    assert (why is None) == (figures["failures"] == [])
    if why:
        assert any(why in f for f in figures["failures"])


def test_registration_figures_count_what_ended_within_the_phase():
    class Background:
        error = None
        # epoch seconds; the phase is [100, 110]
        jobs = [{"status": "done", "submitted": 98.0, "started": 99.0, "ended": 103.0, "seen_ended": 103.1,
                 "run_s": 4.0, "turnaround_s": 5.1},
                {"status": "done", "submitted": 103.1, "started": 103.2, "ended": 107.2, "seen_ended": 107.3,
                 "run_s": 4.0, "turnaround_s": 4.2},
                {"status": "done", "submitted": 107.3, "started": 107.5, "ended": 112.5, "seen_ended": 112.6,
                 "run_s": 5.0, "turnaround_s": 5.3}]

    f = jobs._registration_figures(Background(), 100.0, 110.0)
    assert f["registrations_completed"] == 2 and f["registrations_failed"] == 0
    assert f["registration_run_s_mean"] == pytest.approx(4.0)
    # running 3 + 4 + 2.5 s of the 10 s phase
    assert f["registration_busy_fraction"] == pytest.approx(0.95)
    assert [j["ended"] for j in f["registrations"]] == pytest.approx([3.0, 7.2, 12.5])
