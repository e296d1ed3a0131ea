"""Redis going away and coming back, and a restarted service finding its scenes unchanged."""
from __future__ import annotations

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from service.store.redis import RedisStore

ADMIN = {"Authorization": "Bearer t"}


pytestmark = pytest.mark.usefixtures("fast_registration")


def app_on(url: str) -> TestClient:
    store = RedisStore(url, prefix="fault:", timeout_s=0.5)
    return TestClient(create_app(Settings(sample_scene=False, admin_token="t", store="redis", jobs="inline"),
                                 store=store,
                                 bundles={}), raise_server_exceptions=False)


def test_redis_down_then_back(own_redis, room, frame):
    with app_on(own_redis.url) as c:
        c.put("/admin/scenes/cached", headers=ADMIN, files={"mesh": ("m.ply", room.mesh_ply)})
        c.put("/admin/scenes/cold", headers=ADMIN, files={"mesh": ("m.ply", room.mesh_ply)})
        c.app.state.runtime.cache.forget("cold")   # as if another worker had registered it
        assert c.post("/scenes/cached/localize", files=frame.files(), data=frame.form()).status_code == 200
        own_redis.stop()
        t0 = time.monotonic()
        ready = c.get("/readyz")
        assert ready.status_code == 503 and "unreachable" in ready.json()["detail"]
        # a scene this worker holds is still served, and says so
        r = c.post("/scenes/cached/localize", files=frame.files(), data=frame.form())
        assert r.status_code == 200 and r.json()["served_from_cache"] is True
        # one it never loaded cannot be: 503 with a reason, quickly, never a hang
        r = c.post("/scenes/cold/localize", files=frame.files(), data=frame.form())
        assert r.status_code == 503 and "store" in r.json()["detail"] and "retry-after" in r.headers
        assert c.get("/scenes").status_code == 503
        assert time.monotonic() - t0 < 15
        own_redis.start()  # same port: the client reconnects by itself
        deadline = time.monotonic() + 10
        while c.get("/readyz").status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.2)
        r = c.post("/scenes/cold/localize", files=frame.files(), data=frame.form())
        # the restarted server has no persistence in this test: the scene is gone, and 404 says so
        assert r.status_code == 404


def test_restarted_service_serves_same_scenes(redis_url, redis_prefix, room):
    def client():
        store = RedisStore(redis_url, prefix=redis_prefix)
        return TestClient(create_app(Settings(sample_scene=False, admin_token="t", store="redis", jobs="inline"),
                                 store=store,
                                     bundles={})), store

    c1, s1 = client()
    with c1:
        info = c1.put("/admin/scenes/keep", headers=ADMIN, files={"mesh": ("m.ply", room.mesh_ply)}).json()
        before = s1.get("keep")
    c2, s2 = client()
    with c2:
        assert c2.get("/scenes/keep").json() == info
        after = s2.get("keep")
    assert info["methods"] == ["views"] and sorted(after.arrays()) == sorted(before.arrays())
    for name, arr in before.arrays().items():
        np.testing.assert_array_equal(after.arrays()[name], arr)
    assert after.artifacts["views"].meta == before.artifacts["views"].meta
