"""Faults, each against a redis-server this suite starts on a free loopback port (never the
machine's 6379):

1. Redis stops under load, and later freezes (SIGSTOP): localize of a scene the worker holds is
   served from its cache and says so; a scene it never loaded answers 503 with a reason and
   Retry-After; no request takes longer than a bound set by the Redis timeout; registration
   is refused with 503 and changes nothing; when Redis returns the service recovers by itself.
2. A worker killed (SIGKILL) mid-registration, at each stage of the write (before the first
   batch of chunks, between batches, after all chunks but before the pointer flip), leaves the previous
   version intact; its half-written keys expire by themselves; the next registration works.
   Also a real `reloc serve` killed while it embeds a large mesh.
3. A restarted service (and a restarted Redis) serves every scene registered before, unchanged:
   same SceneInfo, byte-equal mesh and method arrays.

Observed behaviour goes to the tally (section "faults") for the note.
"""
from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter, defaultdict

import httpx
import pytest

from service.app import create_app
from service.settings import REPO_ROOT
from service.store.redis import RedisStore
from tests.reliability.helpers import (
    ADMIN,
    ServeProcess,
    assert_same_record,
    live_server,
    persistent_redis_server,
    serve_env,
    settings,
)
from tests.support import settled

pytestmark = pytest.mark.slow   # every scenario runs for seconds (outages, kills, restarts)

REDIS_TIMEOUT_S = 0.5
# A request may touch Redis a few times (pointer, record, fallback): bounded well below this.
REQUEST_BOUND_S = 6.0


@pytest.fixture
def persistent_redis(tmp_path):
    server = persistent_redis_server(tmp_path)
    server.start()
    try:
        yield server
    finally:
        if server.proc is not None and server.proc.poll() is None:
            os.kill(server.proc.pid, signal.SIGCONT)
        server.stop()


def _put(url: str, mesh: bytes, scene_id: str, semantic: bytes | None = None, **form) -> httpx.Response:
    files = {"mesh": ("m.ply", mesh)}
    if semantic is not None:
        files["semantic_mesh"] = ("s.ply", semantic)
    return httpx.put(f"{url}/admin/scenes/{scene_id}", headers=ADMIN, files=files, data=form, timeout=120)


def _localize(url: str, frame, scene_id: str, timeout: float = 30.0) -> httpx.Response:
    return httpx.post(f"{url}/scenes/{scene_id}/localize", files=frame.files(), data=frame.form(), timeout=timeout)


# ---------------------------------------------------------------------- 1. Redis away under load


@pytest.mark.usefixtures("fast_registration")
def test_redis_stops_and_freezes_under_load(persistent_redis, room, frame, tally):
    prefix = f"fault-{uuid.uuid4().hex[:8]}:"
    store = RedisStore(persistent_redis.url, prefix=prefix, timeout_s=REDIS_TIMEOUT_S)
    app = create_app(settings(store="redis", jobs="inline", queue_size=64, redis_timeout_s=REDIS_TIMEOUT_S),
                     store=store,
                     bundles={})
    log: list[tuple[str, str, int, float, dict]] = []
    phase = {"name": "up"}
    stop = threading.Event()

    with live_server(app) as url:
        assert _put(url, room.mesh_ply, "hot").status_code == 201
        # "cold" scenes are registered but this worker never loads them before their outage
        cold_of = {"stopped": "cold-a", "frozen": "cold-b"}
        for sid in ("cold-a", "cold-b", "spare"):
            assert _put(url, room.mesh_ply, sid).status_code == 201
            app.state.runtime.cache.forget(sid)   # registration warmed it; as if another worker had
        assert _localize(url, frame, "hot").status_code == 200  # this worker now holds "hot"
        cold_before = store.get("cold-a")

        def call(op: str) -> None:
            name = phase["name"]
            t0 = time.monotonic()
            try:
                if op == "scenes":
                    r = httpx.get(f"{url}/scenes/hot", timeout=REQUEST_BOUND_S * 2)
                elif op == "readyz":
                    r = httpx.get(f"{url}/readyz", timeout=REQUEST_BOUND_S * 2)
                else:
                    sid = cold_of.get(name, "spare") if op == "cold" else op
                    r = _localize(url, frame, sid, timeout=REQUEST_BOUND_S * 2)
                status, body = r.status_code, r.json()
                if status >= 400:
                    body = {**body, "retry-after": r.headers.get("retry-after")}
            except httpx.HTTPError as exc:  # a hang shows up here as a client timeout
                status, body = -1, {"error": repr(exc)}
            # a request that straddles two phases belongs to neither
            log.append((name if phase["name"] == name else "transition", op, status, time.monotonic() - t0, body))

        def client(ops: list[str]) -> None:
            while not stop.is_set():
                for op in ops:
                    call(op)

        threads = [threading.Thread(target=client, args=(ops,)) for ops in
                   (["hot", "cold"], ["cold", "scenes"], ["hot", "readyz"])]
        for t in threads:
            t.start()
        time.sleep(1.5)

        # label the phase only once Redis is really gone: a request that checked the version just
        # before the stop is legitimately answered from the store
        phase["name"] = "stopping"
        persistent_redis.stop()
        phase["name"] = "stopped"
        time.sleep(0.3)
        refused = _put(url, room.mesh_ply, "cold-a")  # a replacement while the store is gone
        time.sleep(2.5)
        phase["name"] = "restarting"
        persistent_redis.start()  # same port, same append-only file
        t_back = time.monotonic()
        while httpx.get(f"{url}/readyz", timeout=5).status_code != 200:
            assert time.monotonic() - t_back < 15, "did not recover after Redis came back"
            time.sleep(0.1)
        recovered_s = time.monotonic() - t_back
        phase["name"] = "back"
        time.sleep(1.5)

        phase["name"] = "freezing"
        os.kill(persistent_redis.proc.pid, signal.SIGSTOP)  # accepts connections, never answers
        phase["name"] = "frozen"
        time.sleep(4.0)
        phase["name"] = "thawing"
        os.kill(persistent_redis.proc.pid, signal.SIGCONT)
        t_thaw = time.monotonic()
        while httpx.get(f"{url}/readyz", timeout=5).status_code != 200:
            assert time.monotonic() - t_thaw < 15, "did not recover after Redis thawed"
            time.sleep(0.1)
        phase["name"] = "after thaw"
        time.sleep(1.5)
        stop.set()
        for t in threads:
            t.join(30)
        final_cold = _localize(url, frame, "cold-a")

    by = defaultdict(Counter)
    worst = defaultdict(float)
    for name, op, status, elapsed, _ in log:
        by[(name, op)][status] += 1
        worst[name] = max(worst[name], elapsed)
    summary = {f"{n}/{op}": dict(c) for (n, op), c in sorted(by.items())}  # for assertion messages

    # never an error other than 503, never a hang
    assert all(s in (200, 503) for _, _, s, _, _ in log), Counter(s for _, _, s, _, _ in log)
    assert max(e for _, _, _, e, _ in log) < REQUEST_BOUND_S, max(worst.items(), key=lambda kv: kv[1])
    for outage in ("stopped", "frozen"):
        hot = [(s, b) for n, op, s, _, b in log if n == outage and op == "hot"]
        cold = [(s, b) for n, op, s, _, b in log if n == outage and op == "cold"]
        assert hot and cold, summary
        assert all(s == 200 and b["served_from_cache"] is True for s, b in hot), hot[:3]
        assert all(s == 503 and "store" in b["detail"] and b["retry-after"] for s, b in cold), cold[:3]
        ready = [s for n, op, s, _, _ in log if n == outage and op == "readyz"]
        assert ready and all(s == 503 for s in ready), ready
    for healthy in ("up", "back", "after thaw"):
        answers = [(op, s, b) for n, op, s, _, b in log if n == healthy]
        assert answers and all(s == 200 for _, s, _ in answers), Counter((op, s) for op, s, _ in answers)
        assert all(not b.get("served_from_cache") for op, _, b in answers if op in ("hot", "cold"))
    assert refused.status_code == 503 and "store" in refused.json()["detail"], refused.text
    # the refused replacement changed nothing; the persisted scene came back whole
    assert final_cold.status_code == 200 and final_cold.json()["scene_version"] == 1
    after = store.get("cold-a")
    assert after.version == cold_before.version == 1
    assert_same_record(after, cold_before)
    store.purge()
    def counts(name: str) -> str:
        return ", ".join(f"{op} {'/'.join(f'{s}x{n}' for s, n in sorted(by[(name, op)].items()))}"
                         for op in ("hot", "cold", "scenes", "readyz") if by[(name, op)])

    tally.note("faults", "Redis stopped, then frozen (SIGSTOP), under 3 clients' load",
               f"{len(log)} requests. Stopped: {counts('stopped')} (hot = served_from_cache, cold = 503 + "
               f"Retry-After), PUT {refused.status_code}. Frozen: {counts('frozen')}. Restarted: ready again "
               f"{recovered_s:.2f} s later, then {counts('back')}; after thaw {counts('after thaw')}. "
               f"Worst latency {max(worst.values()):.2f} s (bound {REQUEST_BOUND_S} s, Redis timeout "
               f"{REDIS_TIMEOUT_S} s); no 500, no client timeout; the refused PUT changed nothing")


# ---------------------------------------------------------------------- 2. killed mid-registration

_CHILD = r"""
import os, pickle, signal, sys
import redis
from service.store.redis import RedisStore

url, prefix, record_path, where = sys.argv[1:5]
store = RedisStore(url, prefix=prefix, chunk_bytes=64 * 1024, pending_ttl_s=4)
record = pickle.load(open(record_path, "rb"))
calls = {"n": 0}
execute = redis.client.Pipeline.execute

def dying_execute(self, *a, **k):
    calls["n"] += 1
    if where.startswith("execute-") and calls["n"] == int(where.split("-")[1]):
        os.kill(os.getpid(), signal.SIGKILL)
    return execute(self, *a, **k)

redis.client.Pipeline.execute = dying_execute
if where == "before-commit":
    def die(*a, **k):
        os.kill(os.getpid(), signal.SIGKILL)
    store._commit = die
store.put(record)
print("survived", calls["n"])
"""


def _keys(store: RedisStore) -> set[str]:
    return {k.decode() for k in store._r.scan_iter(match=store.prefix + "*")}


@pytest.mark.parametrize("where", ["execute-1", "execute-2", "before-commit"])
@pytest.mark.usefixtures("fast_registration")
def test_worker_killed_mid_registration_keeps_previous_version(persistent_redis, room, room_factory,
                                                                 frame, tmp_path, tally, where):
    from fastapi.testclient import TestClient

    from core.mesh import SceneMesh
    from service.scene.registration import prepare_record

    prefix = f"kill-{uuid.uuid4().hex[:8]}:"
    store = RedisStore(persistent_redis.url, prefix=prefix, chunk_bytes=64 * 1024)
    client = TestClient(create_app(settings(store="redis", jobs="inline"), store=store, bundles={}))
    with client:
        assert client.put("/admin/scenes/k", headers=ADMIN, files={"mesh": ("m.ply", room.mesh_ply)}).status_code == 201
        before = store.get("k")
        keys_before = _keys(store)
        other = room_factory(max_edge=0.35)
        record = prepare_record(SceneMesh(other.vertices, other.faces, other.colors, None, None),
                                list(client.app.state.runtime.methods.values()), "k")
        (tmp_path / "record.pkl").write_bytes(pickle.dumps(record))
        proc = subprocess.run([sys.executable, "-c", _CHILD, persistent_redis.url, prefix, str(tmp_path / "record.pkl"),
                               where], cwd=REPO_ROOT, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == -signal.SIGKILL, (proc.returncode, proc.stdout, proc.stderr[-2000:])
        leftover = _keys(store) - keys_before - {f"{prefix}seq:k"}
        ttls = [store._r.ttl(k) for k in leftover]
        assert all(0 < t <= 4 for t in ttls), ttls  # pending keys carry their expiry
        # the previous version is still the current one, whole, and it still localises
        after = store.get("k")
        assert store.head("k") == before.info() and after.version == before.version
        assert_same_record(after, before)
        r = client.post("/scenes/k/localize", files=frame.files(), data=frame.form())
        assert r.status_code == 200 and r.json()["scene_version"] == before.version, r.text
        # the half-written keys expire by themselves ...
        deadline = time.monotonic() + 10
        while _keys(store) - keys_before - {f"{prefix}seq:k"}:
            assert time.monotonic() < deadline, "pending keys of the killed registration did not expire"
            time.sleep(0.2)
        # ... and the next registration works, with a version above the abandoned one
        r = client.put("/admin/scenes/k", headers=ADMIN, files={"mesh": ("m.ply", other.mesh_ply)})
        assert r.status_code == 200 and r.json()["version"] == before.version + 2, r.text
        r = client.post("/scenes/k/localize", files=frame.files(), data=frame.form())
        assert r.json()["scene_version"] == before.version + 2 and r.json()["scene_vertices"] == len(other.vertices)
    store.purge()
    tally.note("faults", f"worker SIGKILLed mid-registration ({where})",
               f"previous version {before.version} intact and localising; {len(leftover)} pending keys with "
               f"TTL {sorted(set(ttls))[:3]} s expired by themselves; next registration committed version "
               f"{before.version + 2}")


def test_reloc_serve_killed_while_registering(persistent_redis, model_root, room, room_factory, frame, tmp_path,
                                              tally):
    prefix = f"killsrv-{uuid.uuid4().hex[:8]}:"
    # RELOC_METHODS with the paper method: the mesh encoder (the shipped model) runs too, so the kill lands in
    # seconds of work, and the stored embeddings the test compares are not empty
    env = serve_env(model_root, RELOC_STORE="redis", RELOC_JOBS="inline",
                    RELOC_REDIS_URL=persistent_redis.url, RELOC_REDIS_PREFIX=prefix,
                    RELOC_MAX_VERTICES="1000000", RELOC_METHODS="views,paper")
    store = RedisStore(persistent_redis.url, prefix=prefix)
    # A room, not a flat grid: a flat grid has no views to render and registers too quickly for the kill to
    # land mid-way. 268292 vertices with views to render and embeddings to compute take several seconds,
    # killed after one.
    big_room = room_factory(max_edge=0.03)
    big = big_room.mesh_ply
    a = ServeProcess(env, tmp_path / "a.log")
    try:
        a.wait_ready()
        with httpx.Client(base_url=a.url, timeout=60) as client:  # the version whole, after its learn job
            assert settled(client, _put(a.url, room.mesh_ply, "s"), ADMIN).status_code == 201
        before = store.get("s")
        result: dict = {}

        def register_big() -> None:
            try:
                result["r"] = _put(a.url, big, "s")
            except httpx.HTTPError as exc:
                result["error"] = repr(exc)

        t = threading.Thread(target=register_big)
        t.start()
        time.sleep(1.0)
        killed_while_running = t.is_alive()
        a.kill(signal.SIGKILL)
        t.join(30)
    finally:
        a.kill(signal.SIGKILL)
    assert killed_while_running and "r" not in result, result
    b = ServeProcess(env, tmp_path / "b.log")
    try:
        b.wait_ready()
        info = httpx.get(f"{b.url}/scenes/s", timeout=10).json()
        assert info == before.info(), info
        assert_same_record(store.get("s"), before)
        r = _localize(b.url, frame, "s")
        assert r.status_code == 200 and r.json()["scene_version"] == before.version
        assert _put(b.url, room.mesh_ply, "s").status_code == 200
    finally:
        b.kill(signal.SIGTERM)
    store.purge()
    assert before.artifacts["paper"].arrays["embeddings"].size > 0 and before.info()["methods"] == ["paper", "views"]
    tally.note("faults", f"reloc serve SIGKILLed while registering a {len(big_room.vertices)}-vertex mesh",
               f"client got {result.get('error', '')[:40]}...; restarted service serves version {before.version} "
               "unchanged (embeddings equal), localises, accepts the next registration")


# ---------------------------------------------------------------------- 3. restarts


def test_restarted_service_and_redis_serve_same_scenes(persistent_redis, model_root, room, room_factory, frame,
                                                       tmp_path, tally):
    prefix = f"restart-{uuid.uuid4().hex[:8]}:"
    env = serve_env(model_root, RELOC_STORE="redis", RELOC_JOBS="inline",
                    RELOC_REDIS_URL=persistent_redis.url, RELOC_REDIS_PREFIX=prefix)
    store = RedisStore(persistent_redis.url, prefix=prefix)
    a = ServeProcess(env, tmp_path / "a.log")
    try:
        a.wait_ready()
        assert _put(a.url, room.mesh_ply, "plain").status_code == 201
        assert _put(a.url, room.mesh_ply, "semantic", room.semantic_ply,
                    dynamic_classes="[[200, 30, 30]]").status_code == 201
        assert _put(a.url, room.mesh_ply, "ydown", up="[0, -1, 0]").status_code == 201
        for e in (0.5, 0.35, 0.3):
            assert _put(a.url, room_factory(max_edge=e).mesh_ply, "replaced").status_code in (200, 201)
        listed = httpx.get(f"{a.url}/scenes", timeout=10).json()
        before = {s["scene_id"]: store.get(s["scene_id"]) for s in listed["scenes"]}
        versions = {sid: _localize(a.url, frame, sid).json()["scene_version"] for sid in before}
    finally:
        a.kill(signal.SIGTERM)
    persistent_redis.stop()  # and Redis too
    persistent_redis.start()
    b = ServeProcess(env, tmp_path / "b.log")
    try:
        b.wait_ready()
        assert httpx.get(f"{b.url}/scenes", timeout=10).json() == listed
        for sid, rec in before.items():
            assert httpx.get(f"{b.url}/scenes/{sid}", timeout=10).json() == rec.info()
            now = store.get(sid)
            assert_same_record(now, rec)
            assert list(now.mesh.up) == list(rec.mesh.up)
            r = _localize(b.url, frame, sid)
            assert r.status_code == 200 and r.json()["scene_version"] == versions[sid]
    finally:
        b.kill(signal.SIGTERM)
    store.purge()
    assert versions["replaced"] == 3 and before["semantic"].info()["static_vertices"] < len(room.vertices)
    tally.note("faults", "service restarted (SIGTERM) and Redis restarted (AOF)",
               f"{len(before)} scenes ({', '.join(f'{k} v{v}' for k, v in sorted(versions.items()))}) listed and "
               "served unchanged: SceneInfo equal, mesh and method arrays byte-equal")
