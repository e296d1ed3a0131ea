"""Logs, metrics rendering, settings, admission: the operational pieces on their own."""
from __future__ import annotations

import json
import logging
import threading

import pytest
from pydantic import ValidationError

from service.admission import Admission
from service.api.logs import JsonFormatter, request_id_var
from service.errors import Saturated
from service.metrics import Metrics
from service.settings import Settings


def test_json_log_line_carries_request_id_and_extras():
    record = logging.LogRecord("reloc.test", logging.INFO, __file__, 1, "hello %s", ("world",), None)
    record.scene_id = "office"
    token = request_id_var.set("rid-1")
    try:
        line = json.loads(JsonFormatter().format(record))
    finally:
        request_id_var.reset(token)
    assert line["msg"] == "hello world" and line["level"] == "info" and line["request_id"] == "rid-1"
    assert line["scene_id"] == "office" and line["ts"].endswith("Z")


def test_metrics_text_format():
    m = Metrics()
    m.requests.inc("GET", "/healthz", "200")
    m.requests.inc("GET", "/healthz", "200")
    m.latency.observe(0.03, "GET", "/healthz")
    m.outcomes.inc("failed", 'we"ird')
    text = m.render()
    assert 'reloc_http_requests_total{method="GET",route="/healthz",status="200"} 2' in text
    assert 'reloc_http_request_duration_seconds_bucket{method="GET",route="/healthz",le="0.025"} 0' in text
    assert 'reloc_http_request_duration_seconds_bucket{method="GET",route="/healthz",le="0.05"} 1' in text
    assert 'reloc_http_request_duration_seconds_bucket{method="GET",route="/healthz",le="+Inf"} 1' in text
    assert 'reason="we\\"ird"' in text
    assert "# TYPE reloc_http_requests_total counter" in text


def test_admission_bounds_concurrency():
    a = Admission(2, "things", retry_after_s=4)
    inside = threading.Barrier(3)
    release = threading.Event()

    def hold():
        with a.slot():
            inside.wait()
            release.wait()

    threads = [threading.Thread(target=hold) for _ in range(2)]
    for t in threads:
        t.start()
    inside.wait()
    with pytest.raises(Saturated) as err:
        with a.slot():
            pass
    assert err.value.retry_after_s == 4
    release.set()
    for t in threads:
        t.join()
    assert a.inside == 0
    with a.slot():
        assert a.inside == 1


def test_settings_from_environment(monkeypatch):
    monkeypatch.setenv("RELOC_PORT", "9001")
    monkeypatch.setenv("RELOC_STORE", "redis")
    monkeypatch.setenv("RELOC_API_KEYS", " a, b ,,")
    monkeypatch.setenv("RELOC_ADMIN_TOKEN", "  ")
    monkeypatch.setenv("RELOC_WORKERS", "2")
    monkeypatch.setenv("RELOC_ORT_THREADS", "0")
    s = Settings()
    assert s.port == 9001 and s.store == "redis" and s.api_key_list == ["a", "b"]
    assert s.admin_token is None  # blank means unset: admin disabled
    assert s.max_vertices == 500_000 and s.host == "127.0.0.1"
    assert s.onnx_threads >= 1


def test_settings_reject_bad_values(monkeypatch):
    monkeypatch.setenv("RELOC_STORE", "postgres")
    with pytest.raises(ValidationError):
        Settings()


def test_secrets_compared_in_constant_time(monkeypatch):
    """Tokens and keys go through hmac.compare_digest, every key of the list each time."""
    import hmac

    from fastapi import HTTPException

    import service.api.deps as deps

    calls: list[tuple[bytes, bytes]] = []
    original = hmac.compare_digest

    def spy(a, b):
        calls.append((a, b))
        return original(a, b)

    monkeypatch.setattr(deps.hmac, "compare_digest", spy)
    s = Settings(admin_token="tok", api_keys="k1,k2,k3")
    deps.require_admin(s, "Bearer tok")
    with pytest.raises(HTTPException) as err:
        deps.require_admin(s, "Bearer tok2")
    assert err.value.status_code == 401 and calls == [(b"tok", b"tok"), (b"tok2", b"tok")]
    calls.clear()
    deps.require_api_key(s, "k1")
    assert len(calls) == 3  # no early exit on the first match
    with pytest.raises(HTTPException):
        deps.require_api_key(s, None)


def test_queue_place_held_until_work_ends_even_if_client_leaves():
    import asyncio
    import threading

    from service.runtime import Runtime
    from service.store import MemoryStore

    runtime = Runtime(Settings(queue_size=1, sample_scene=False), MemoryStore(), {})
    started, finish = threading.Event(), threading.Event()

    def slow(*_args):
        started.set()
        finish.wait(5)
        return {"done": True}

    runtime.localize_sync = slow

    async def scenario():
        task = asyncio.create_task(runtime.localize("s", b"", b"", 1, 1, 1, 1, 1000))
        await asyncio.to_thread(started.wait, 5)
        task.cancel()  # the client hung up
        await asyncio.sleep(0.05)
        assert runtime.localize_queue.inside == 1  # the work still runs and still counts
        with pytest.raises(Saturated):
            await runtime.localize("s", b"", b"", 1, 1, 1, 1, 1000)
        finish.set()
        await asyncio.to_thread(lambda: runtime.localize_pool.submit(lambda: None).result(5))
        await asyncio.sleep(0.05)
        assert runtime.localize_queue.inside == 0
        assert await runtime.localize("s", b"", b"", 1, 1, 1, 1, 1000) == {"done": True}

    try:
        asyncio.run(scenario())
    finally:
        finish.set()
        runtime.close()


def test_job_thread_runs_at_lower_priority():
    """Registrations and learning take seconds to minutes of CPU; in the embedded setup their
    thread is niced so that localisations get the cores first. Localisation threads keep theirs."""
    import os

    from service.runtime import Runtime
    from service.store import MemoryStore

    runtime = Runtime(Settings(sample_scene=False, worker_nice=7), MemoryStore(), {})
    try:
        def niceness() -> int:
            return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

        base = niceness()
        job = runtime.jobs._pools["register"].submit(niceness).result()
        loc = runtime.localize_pool.submit(niceness).result()
        assert job == min(19, base + 7)
        assert loc == base
    finally:
        runtime.close()


def test_the_methods_a_deployment_runs(monkeypatch):
    """RELOC_METHOD answers when a localisation names none; RELOC_METHODS are those
    registration prepares (each after what it requires); the default method's alone by default."""
    for key in ("RELOC_METHOD", "RELOC_METHODS", "RELOC_PRESET"):
        monkeypatch.delenv(key, raising=False)
    assert Settings().method == "views" and Settings().method_names == ["views"]
    assert Settings(methods="views,paper").method_names == ["views", "paper"]
    assert Settings(method="paper").method_names == ["paper"]
    assert Settings(method="paper", methods="views").method_names == ["views", "paper"]
    assert Settings(method="hybrid").method_names == ["views", "gatsloc", "hybrid"]   # what it requires first
    assert Settings(methods=" paper , views ,").method_names == ["paper", "views"]
    monkeypatch.setenv("RELOC_METHODS", "views,paper")
    monkeypatch.setenv("RELOC_METHOD", "paper")
    assert Settings().method_names == ["views", "paper"] and Settings().method == "paper"
    with pytest.raises(Exception, match="unknown method"):
        Settings(method="no-such-method")
    with pytest.raises(Exception, match="unknown method"):
        Settings(methods="views,nope")


def test_presets_choose_the_algorithm_knobs(monkeypatch):
    """RELOC_PRESET: a name for every method that has it (the others keep their default), or
    method=preset pairs; unknown names are refused when the settings are read."""
    import methods

    monkeypatch.delenv("RELOC_PRESET", raising=False)
    assert Settings().presets == {"views": "default"}
    assert Settings(preset="sparse", methods="views,paper").presets == {"views": "sparse", "paper": "default"}
    assert Settings(preset="views=dense,paper=no-icp", methods="views,paper").presets == \
        {"views": "dense", "paper": "no-icp"}
    for bad in ("no-such-preset", "paper=sparse", "hybrid=default"):
        with pytest.raises(ValidationError):
            Settings(preset=bad)
    sparse = methods.configure("views", Settings(preset="sparse").presets)
    assert sparse.index.positions == 24 and methods.configure("views").index.positions == 160
    assert methods.configure("views", {"views": "static-surfaces"}).retrieve.movable_icp is False


def test_runtime_overrides_are_merged_over_the_preset():
    from service.runtime import Runtime
    from service.store import MemoryStore

    runtime = Runtime(Settings(sample_scene=False, preset="sparse"), MemoryStore(), {},
                      overrides={"views": {"confidence_threshold": 0.3, "retrieve": {"movable_weight": 0.5}}})
    try:
        conf = runtime.methods["views"].config
        assert conf.index.positions == 24 and conf.confidence_threshold == 0.3
        assert conf.retrieve.movable_weight == 0.5 and conf.retrieve.movable_icp is True
        assert not runtime.needs_models and runtime.readiness_problem() is None
    finally:
        runtime.close()
    with pytest.raises(ValueError, match="no field"):
        Runtime(Settings(sample_scene=False), MemoryStore(), {}, overrides={"views": {"positions": 24}})


def test_variables_that_are_not_settings_are_ignored(monkeypatch):
    """Algorithm knobs are method presets, not variables: an environment that sets them as
    RELOC_* still starts the service (extra='ignore'), with the defaults."""
    monkeypatch.setenv("RELOC_VIEW_POSITIONS", "7")
    monkeypatch.setenv("RELOC_LOCALIZE_METHOD", "paper")
    s = Settings()
    assert s.method == "views" and not hasattr(s, "view_positions") and not hasattr(s, "localize_method")
