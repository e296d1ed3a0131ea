"""SceneStore behaviour, the same for the in-memory and the Redis store, plus the Redis layout
(chunks, pointer flipped last, pending and replaced versions expiring) and the worker cache."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import redis

from core.mesh import MeshArrays
from methods.base import Artifacts
from service.store import MemoryStore, SceneCache, SceneRecord, StoreUnavailable, VersionConflict
from service.store.redis import RedisStore


def make_record(scene_id: str = "office", n: int = 500, dim: int = 768, seed: int = 0) -> SceneRecord:
    """A record of random arrays: the mesh, and the artifacts of two methods (the store sees
    them as named arrays and JSON metadata, whatever they mean)."""
    rng = np.random.default_rng(seed)
    mesh = MeshArrays(rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, n, size=(2 * n, 3)).astype(np.int32),
                      rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 255, (n, 3)).astype(np.uint8),
                      rng.random(n) > 0.2, np.array([0.0, -1.0, 0.0]))
    artifacts = {
        "paper": Artifacts({"embeddings": rng.normal(size=(n, dim)).astype(np.float16)},
                           {"center": [0.5, 1.0, -2.0], "scale": 3.25, "model": "m"}, 1),
        "views": Artifacts({"view_depth": rng.random((7, 12)).astype(np.float16),
                            "view_poses": np.tile(np.eye(4, dtype=np.float32), (7, 1, 1)),
                            "empty": np.zeros(0, np.uint8)}, {"views": 7, "icp_grid": None}, 3),
    }
    return SceneRecord(scene_id, "m", mesh, "2026-12-12T00:00:00Z", artifacts)


def embeddings(record: SceneRecord) -> np.ndarray:
    return record.artifacts["paper"].arrays["embeddings"]


@pytest.fixture(params=["memory", pytest.param("redis", marks=pytest.mark.redis)])
def store(request):
    if request.param == "memory":
        yield MemoryStore()
    else:
        url, prefix = request.getfixturevalue("redis_url"), request.getfixturevalue("redis_prefix")
        s = RedisStore(url, prefix=prefix, chunk_bytes=64 * 1024)
        yield s
        s.close()


def test_put_get_roundtrip(store):
    rec = make_record()
    version, replaced = store.put(rec)
    assert (version, replaced) == (1, False)
    got = store.get("office")
    assert got is not None and got.version == 1
    arrays = got.arrays()
    assert sorted(arrays) == sorted(rec.arrays()) and "paper.embeddings" in arrays and "vertices" in arrays
    for name, arr in rec.arrays().items():
        np.testing.assert_array_equal(arrays[name], arr)
        assert arrays[name].dtype == arr.dtype and arrays[name].shape == arr.shape
    np.testing.assert_allclose(got.mesh.up, rec.mesh.up)
    for method, art in rec.artifacts.items():
        assert got.artifacts[method].meta == art.meta and got.artifacts[method].format == art.format
    assert got.model == "m" and got.registered_at == rec.registered_at
    assert store.head("office") == rec.info()
    assert store.head("office")["static_vertices"] == int(rec.mesh.static.sum())
    assert store.head("office")["methods"] == ["paper", "views"] and store.head("office")["learning"] is None


def test_versions_grow_and_survive_delete(store):
    assert store.put(make_record(seed=1)) == (1, False)
    assert store.put(make_record(seed=2)) == (2, True)
    got = store.get("office")
    np.testing.assert_array_equal(got.mesh.vertices, make_record(seed=2).mesh.vertices)
    assert store.delete("office") is True
    assert store.delete("office") is False
    assert store.head("office") is None and store.get("office") is None
    # A re-registered scene never reuses a version a worker may still have cached.
    assert store.put(make_record(seed=3)) == (3, False)


def test_list_sorted(store):
    for sid in ("b", "a", "c.1"):
        store.put(make_record(sid, n=10))
    assert [s["scene_id"] for s in store.list()] == ["a", "b", "c.1"]
    store.delete("b")
    assert [s["scene_id"] for s in store.list()] == ["a", "c.1"]


def test_bad_record_rejected(store):
    rec = make_record()
    rec.mesh.vertices = rec.mesh.vertices.astype(np.float64)
    with pytest.raises(ValueError, match="vertices must be float32"):
        store.put(rec)
    rec = make_record()
    rec.mesh.static = rec.mesh.static[:-1]
    with pytest.raises(ValueError, match="static has"):
        store.put(rec)
    for method, name in (("views", "a.b"), ("vi:ews", "x"), ("views", "")):
        rec = make_record()
        rec.artifacts[method] = Artifacts({name: np.zeros(3, np.uint8)})
        with pytest.raises(ValueError, match="artifact name"):
            store.put(rec)
    assert store.head("office") is None


def test_the_methods_arrays_the_caller_reads(store):
    """get(methods=...) names the methods whose arrays the caller reads: the Redis store leaves
    the others' unread (their entries keep the metadata, without arrays); the mesh is always read."""
    rec = make_record()
    store.put(rec)
    lean = store.get("office", methods=("views",))
    assert sorted(lean.artifacts) == ["paper", "views"] and lean.info()["methods"] == ["paper", "views"]
    np.testing.assert_array_equal(lean.artifacts["views"].arrays["view_depth"],
                                  rec.artifacts["views"].arrays["view_depth"])
    np.testing.assert_array_equal(lean.mesh.faces, rec.mesh.faces)
    assert lean.artifacts["paper"].meta == rec.artifacts["paper"].meta
    if isinstance(store, RedisStore):
        assert lean.artifacts["paper"].arrays == {}
    full = store.get("office", methods=None)
    np.testing.assert_array_equal(embeddings(full), embeddings(rec))
    assert store.get("office", methods=()).mesh.vertices.shape == rec.mesh.vertices.shape


def test_redis_layout_chunks_and_expiry(redis_url, redis_prefix):
    s = RedisStore(redis_url, prefix=redis_prefix, chunk_bytes=64 * 1024, grace_s=30)
    r = redis.Redis.from_url(redis_url)
    s.put(make_record(n=2000, seed=1))
    chunk_keys = r.keys(f"{redis_prefix}v:office:1:a:paper.embeddings:*")
    assert len(chunk_keys) == int(np.ceil(2000 * 768 * 2 / (64 * 1024)))
    assert all(r.ttl(k) == -1 for k in chunk_keys)  # committed versions are permanent
    s.put(make_record(n=2000, seed=2))
    old = r.keys(f"{redis_prefix}v:office:1:*")
    assert old and all(0 < r.ttl(k) <= 30 for k in old)  # replaced version expires after the grace
    assert all(r.ttl(k) == -1 for k in r.keys(f"{redis_prefix}v:office:2:*"))
    np.testing.assert_array_equal(embeddings(s.get("office")), embeddings(make_record(n=2000, seed=2)))


def test_redis_unfinished_registration_leaves_previous_intact(redis_url, redis_prefix):
    s = RedisStore(redis_url, prefix=redis_prefix, pending_ttl_s=60)
    s.put(make_record(seed=1))
    # A registration that died after writing its chunks but before the commit script:
    r = redis.Redis.from_url(redis_url)
    r.incr(f"{redis_prefix}seq:office")
    r.set(f"{redis_prefix}v:office:2:meta", b"{}", ex=60)
    r.set(f"{redis_prefix}v:office:2:a:vertices:0", b"x" * 10, ex=60)
    got = s.get("office")
    assert got.version == 1
    np.testing.assert_array_equal(got.mesh.vertices, make_record(seed=1).mesh.vertices)
    assert 0 < r.ttl(f"{redis_prefix}v:office:2:meta") <= 60  # garbage expires by itself
    assert s.put(make_record(seed=3))[0] == 3


def test_redis_record_of_another_layout_reads_back_without_methods(redis_url, redis_prefix):
    """A record whose metadata has another layout (RECORD_FORMAT) is read back with its mesh and
    no method's artifacts: every method then answers 'register it again', none misreads it."""
    import json

    from service.store.base import RECORD_FORMAT

    s = RedisStore(redis_url, prefix=redis_prefix)
    rec = make_record()
    s.put(rec)
    r = redis.Redis.from_url(redis_url)
    key = f"{redis_prefix}v:office:1:meta"
    meta = json.loads(r.get(key))
    assert meta["format"] == RECORD_FORMAT
    r.set(key, json.dumps({**meta, "format": RECORD_FORMAT - 1}))
    got = s.get("office")
    assert got.artifacts == {} and got.info()["methods"] == []
    np.testing.assert_array_equal(got.mesh.vertices, rec.mesh.vertices)


def test_redis_follows_pointer_when_version_vanished(redis_url, redis_prefix):
    s = RedisStore(redis_url, prefix=redis_prefix)
    s.put(make_record(seed=1))
    s.put(make_record(seed=2))
    r = redis.Redis.from_url(redis_url)
    for k in r.keys(f"{redis_prefix}v:office:1:*"):
        r.delete(k)
    got = s.get("office", version=1)
    assert got.version == 2


def test_redis_conflict_when_newer_committed(redis_url, redis_prefix):
    s = RedisStore(redis_url, prefix=redis_prefix)
    s.put(make_record(seed=1))
    r = redis.Redis.from_url(redis_url)
    r.incrby(f"{redis_prefix}seq:office", 5)  # as if newer registrations were under way ...
    s.put(make_record(seed=2))                # ... and one of them (version 7) committed
    r.set(f"{redis_prefix}seq:office", 3)     # an older registration now tries to commit 4
    with pytest.raises(VersionConflict):
        s.put(make_record(seed=3))
    assert s.head("office")["version"] == 7


def test_redis_down_is_store_unavailable(own_redis):
    s = RedisStore(own_redis.url, prefix="t:", timeout_s=0.5)
    s.put(make_record())
    own_redis.stop()
    with pytest.raises(StoreUnavailable):
        s.head("office")
    with pytest.raises(StoreUnavailable):
        s.ping()


def test_prefix_isolation(redis_url, redis_prefix):
    a = RedisStore(redis_url, prefix=redis_prefix + "a:")
    b = RedisStore(redis_url, prefix=redis_prefix + "b:")
    a.put(make_record("x", n=5))
    assert b.head("x") is None and b.list() == []
    assert a.purge() > 0 and a.head("x") is None


# ---------------------------------------------------------------------- cache


class CountingBuild:
    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, record: SceneRecord) -> tuple[int, float]:
        self.calls += 1
        return record.version, float(record.mesh.vertices[0, 0])


def test_cache_hits_and_sees_replacements(store):
    build = CountingBuild()
    cache = SceneCache(store, build, capacity=2)
    assert cache.get("office") is None
    store.put(make_record(seed=1))
    prepared, version, stale = cache.get("office")
    assert version == 1 and prepared[0] == 1 and not stale
    cache.get("office")
    assert build.calls == 1 and cache.hits == 1
    store.put(make_record(seed=2))
    prepared, version, _ = cache.get("office")
    assert version == 2 and prepared[0] == 2 and build.calls == 2
    assert len(cache) == 1  # the replaced version was dropped
    store.delete("office")
    assert cache.get("office") is None and len(cache) == 0


def test_cache_bounded_lru(store):
    cache = SceneCache(store, CountingBuild(), capacity=2)
    for sid in ("a", "b", "c"):
        store.put(make_record(sid, n=10))
        cache.get(sid)
    assert len(cache) == 2
    cache.get("a")  # evicted earlier: rebuilt
    assert cache.misses == 4


def test_cache_single_build_under_concurrency():
    store = MemoryStore()
    store.put(make_record(n=10))
    gate = threading.Event()

    class Slow(CountingBuild):
        def __call__(self, record):
            gate.wait(2)
            return super().__call__(record)

    build = Slow()
    cache = SceneCache(store, build)
    threads = [threading.Thread(target=cache.get, args=("office",)) for _ in range(6)]
    for t in threads:
        t.start()
    gate.set()
    for t in threads:
        t.join()
    assert build.calls == 1


def test_cache_serves_cached_version_when_store_down(own_redis):
    s = RedisStore(own_redis.url, prefix="t:", timeout_s=0.5)
    s.put(make_record())
    cache = SceneCache(s, CountingBuild())
    assert cache.get("office")[1] == 1
    own_redis.stop()
    prepared, version, stale = cache.get("office")
    assert version == 1 and stale
    with pytest.raises(StoreUnavailable):
        cache.get("never-cached")


@pytest.mark.parametrize("bad", ["a:b", "*", "x y", ".hidden", "a" * 65, "ids"[:0]])
def test_redis_refuses_ids_outside_key_space(redis_url, redis_prefix, bad):
    s = RedisStore(redis_url, prefix=redis_prefix)
    with pytest.raises(ValueError):
        s.head(bad)
    with pytest.raises(ValueError):
        s.put(make_record(bad, n=5))


def test_put_if_absent(store):
    store.put(make_record(seed=1), if_absent=True)
    with pytest.raises(VersionConflict, match="exists"):
        store.put(make_record(seed=2), if_absent=True)
    assert store.head("office")["version"] == 1
    np.testing.assert_array_equal(store.get("office").mesh.vertices, make_record(seed=1).mesh.vertices)


# ---------------------------------------------------------------------- learned artifacts and claims


def learned(seed: int = 5) -> dict[str, Artifacts]:
    rng = np.random.default_rng(seed)
    return {"learned": Artifacts({"table": rng.normal(size=(500, 8)).astype(np.float16)}, {"steps": 3}, 2)}


def test_add_artifacts_grows_the_current_version_only(store):
    rec = make_record()
    store.put(rec)
    before = store.get("office")
    info = store.add_artifacts("office", 1, learned())
    assert info["version"] == 1 and info["methods"] == ["learned", "paper", "views"]
    assert store.head("office")["methods"] == info["methods"]
    got = store.get("office")
    assert got.version == 1 and got.artifacts["learned"].meta == {"steps": 3} and got.artifacts["learned"].format == 2
    np.testing.assert_array_equal(got.artifacts["learned"].arrays["table"], learned()["learned"].arrays["table"])
    np.testing.assert_array_equal(embeddings(got), embeddings(rec))
    assert sorted(before.artifacts) == ["paper", "views"]  # what a reader holds stays as it read it
    store.put(make_record(seed=1))
    with pytest.raises(VersionConflict):
        store.add_artifacts("office", 1, learned())
    assert store.head("office")["version"] == 2 and "learned" not in store.head("office")["methods"]
    store.delete("office")
    with pytest.raises(VersionConflict):
        store.add_artifacts("office", 2, learned())


def test_claims_decide_between_a_commit_and_a_cancel(store):
    from service.store.base import CANCELLED, COMMITTED, ClaimTaken

    assert store.claimed("job:a") is None
    assert store.claim("job:a", CANCELLED, 60) == CANCELLED
    assert store.claim("job:a", COMMITTED, 60) == CANCELLED  # the first value stays
    with pytest.raises(ClaimTaken) as taken:
        store.put(make_record(), claim="job:a")
    assert taken.value.value == CANCELLED and store.head("office") is None
    version, _ = store.put(make_record(), claim="job:b")
    assert store.claimed("job:b") == COMMITTED and store.claim("job:b", CANCELLED, 60) == COMMITTED
    with pytest.raises(ClaimTaken) as again:  # a job run again after its commit writes nothing more
        store.put(make_record(seed=2), claim="job:b")
    assert again.value.value == COMMITTED and store.head("office")["version"] == version
    store.claim("job:c", CANCELLED, 60)
    with pytest.raises(ClaimTaken):
        store.add_artifacts("office", version, learned(), claim="job:c")
    assert "learned" not in store.head("office")["methods"]
    store.add_artifacts("office", version, learned(), claim="job:d")
    assert store.claimed("job:d") == COMMITTED and "learned" in store.head("office")["methods"]


def test_semantic_colours_are_kept_for_the_methods_that_learn_later(store):
    import dataclasses

    rec = make_record()
    semantic = np.random.default_rng(3).integers(0, 255, (500, 3)).astype(np.uint8)
    rec = dataclasses.replace(rec, mesh=dataclasses.replace(rec.mesh, semantic_colors=semantic))
    store.put(rec)
    np.testing.assert_array_equal(store.get("office").mesh.semantic_colors, semantic)
    store.put(make_record(seed=4))
    assert store.get("office").mesh.semantic_colors is None


def test_cache_loads_a_version_again_when_it_gains_methods(store):
    store.put(make_record())
    builds = []
    cache = SceneCache(store, lambda r: builds.append(sorted(r.artifacts)) or sorted(r.artifacts))
    assert cache.get("office")[0] == ["paper", "views"]
    assert cache.get("office")[0] == ["paper", "views"] and len(builds) == 1
    store.add_artifacts("office", 1, learned())
    got, version, _ = cache.get("office")
    assert got == ["learned", "paper", "views"] and version == 1 and len(builds) == 2 and len(cache) == 1
