"""20 parallel localisations while the same scene is replaced 5 times: every answer is a 200
from one whole version. The versions have different vertex counts, so an answer's
(scene_version, scene_vertices) pair tells which arrays it really used; a mix of two versions
would show as a pair that no registration produced. With Redis, two apps (two workers with
caches of their own) share the store and the calls alternate between them.
"""
from __future__ import annotations

import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack

import httpx
import pytest

from service.app import create_app
from service.store import MemoryStore
from service.store.redis import RedisStore
from tests.reliability.helpers import ADMIN, live_server, settings

CALLERS = 20
REPLACEMENTS = 5
EDGES = (0.5, 0.45, 0.4, 0.35, 0.3, 0.25)  # six versions, six vertex counts


@pytest.mark.slow
@pytest.mark.usefixtures("fast_registration")
@pytest.mark.parametrize("kind", ["memory", pytest.param("redis", marks=pytest.mark.redis)])
def test_parallel_localize_during_replacements(kind, room_factory, frame, request, tally):
    meshes = [room_factory(max_edge=e) for e in EDGES]
    assert len({len(m.vertices) for m in meshes}) == len(meshes)
    prefix = f"conc-{uuid.uuid4().hex[:8]}:"
    stores = [MemoryStore()] if kind == "memory" else \
        [RedisStore(request.getfixturevalue("private_redis").url, prefix=prefix) for _ in range(2)]
    apps = [create_app(settings(store=kind, jobs="inline", queue_size=64, localize_threads=2), store=s, bundles={})
            for s in stores]
    answers: list[tuple[int, int, float, dict | str]] = []  # (caller, status, t, body)
    vertices_of: dict[int, int] = {}
    stop = threading.Event()
    with ExitStack() as stack:
        urls = [stack.enter_context(live_server(app)) for app in apps]
        r = httpx.put(f"{urls[0]}/admin/scenes/busy", headers=ADMIN, files={"mesh": ("m.ply", meshes[0].mesh_ply)},
                      timeout=60)
        assert r.status_code == 201, r.text
        vertices_of[r.json()["version"]] = r.json()["vertices"]

        def caller(i: int) -> int:
            url = urls[i % len(urls)]
            n = 0
            with httpx.Client(timeout=120) as client:
                while n == 0 or not stop.is_set():
                    resp = client.post(f"{url}/scenes/busy/localize", files=frame.files(), data=frame.form())
                    is_json = resp.headers.get("content-type", "").startswith("application/json")
                    body = resp.json() if is_json else resp.text
                    answers.append((i, resp.status_code, time.monotonic(), body))
                    n += 1
            return n

        with ThreadPoolExecutor(CALLERS) as pool:
            futures = [pool.submit(caller, i) for i in range(CALLERS)]
            time.sleep(0.5)
            for k, mesh in enumerate(meshes[1:REPLACEMENTS + 1]):
                r = httpx.put(f"{urls[k % len(urls)]}/admin/scenes/busy", headers=ADMIN,
                              files={"mesh": ("m.ply", mesh.mesh_ply)}, timeout=120)
                assert r.status_code == 200, r.text
                vertices_of[r.json()["version"]] = r.json()["vertices"]
                time.sleep(0.4)
            stop.set()
            calls = [f.result(timeout=300) for f in futures]
        final = httpx.get(f"{urls[-1]}/scenes/busy", timeout=10).json()
    for s in stores:
        if isinstance(s, RedisStore):
            s.purge()
            break

    bad = [(s, b) for _, s, _, b in answers if s != 200]
    assert not bad, bad[:3]
    assert len(vertices_of) == REPLACEMENTS + 1 and final["version"] == max(vertices_of)
    seen = set()
    for _, _, _, body in answers:
        v = body["scene_version"]
        assert body["scene_vertices"] == vertices_of[v], body  # one whole version, never a mix
        seen.add(v)
    # each caller's successive answers never go back to an older version
    for i in range(CALLERS):
        mine = [b["scene_version"] for c, _, _, b in sorted(answers, key=lambda a: a[2]) if c == i]
        assert mine == sorted(mine), (i, mine)
    assert len(seen) >= 3, seen  # the replacements really overlapped the calls
    assert min(calls) >= 1
    tally.note("concurrency", kind, f"{CALLERS} callers, {len(answers)} localisations, {REPLACEMENTS} replacements "
               f"through {len(urls)} worker(s): all 200, versions answered {sorted(seen)}, each with its own "
               "vertex count, per-caller versions monotonic")
