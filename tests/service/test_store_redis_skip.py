"""A scene record through the Redis store and back into a worker: the arrays of the methods a
worker does not run are not read, and the views method's stored tables (the ICP grids, the
coarse thumbnails) are used as stored instead of being computed again."""
from __future__ import annotations

import dataclasses
import uuid

import numpy as np
import pytest

from core.mesh import SceneMesh
from methods import build
from methods.base import Artifacts
from service.scene.registration import load_record, prepare_record
from service.store.base import SceneRecord
from service.store.redis import RedisStore

pytestmark = pytest.mark.redis


@pytest.fixture(scope="module")
def views():
    return build("views", {"views": "sparse"})


@pytest.fixture(scope="module")
def record(views, room) -> SceneRecord:
    mesh = SceneMesh(room.vertices, room.faces, room.colors, room.semantic, room.movable, np.array([0.0, 0.0, 1.0]))
    out = prepare_record(mesh, [views], "grid")
    out.version = 1
    return out


@pytest.fixture
def store(redis_url):
    s = RedisStore(redis_url, prefix=f"test-skip-{uuid.uuid4().hex[:8]}:")
    yield s
    s.purge()
    s.close()


def with_array(record: SceneRecord, method: str, name: str, array: np.ndarray | None,
               **meta) -> SceneRecord:
    """A copy of `record` with one array of `method` replaced (None: removed) and meta updated."""
    art = record.artifacts[method]
    arrays = {k: v for k, v in art.arrays.items() if k != name}
    if array is not None:
        arrays[name] = array
    new = Artifacts(arrays, {**art.meta, **meta}, art.format)
    return dataclasses.replace(record, artifacts={**record.artifacts, method: new})


def test_redis_get_reads_only_the_methods_named(store, record):
    other = Artifacts({"embeddings": np.ones((len(record.mesh), 8), np.float16)}, {"model": "m"})
    both = dataclasses.replace(record, artifacts={**record.artifacts, "paper": other})
    version, _ = store.put(both)
    full = store.get("grid", version)
    lean = store.get("grid", version, methods=("views",))
    np.testing.assert_array_equal(full.artifacts["paper"].arrays["embeddings"], other.arrays["embeddings"])
    assert lean.artifacts["paper"].arrays == {} and lean.artifacts["paper"].meta == {"model": "m"}
    for name, arr in record.artifacts["views"].arrays.items():
        np.testing.assert_array_equal(lean.artifacts["views"].arrays[name], arr)
    np.testing.assert_array_equal(lean.mesh.static, record.mesh.static)
    only_paper = store.get("grid", version, methods=("paper",))
    assert only_paper.artifacts["views"].arrays == {} and only_paper.artifacts["paper"].arrays
    # the worker that runs only the views method loads it from the lean record
    scene = load_record(lean, [build("views", {"views": "sparse"})])
    assert list(scene.states) == ["views"]


def test_stored_icp_grid_is_read_back_and_used(store, record, views, monkeypatch):
    """Registration stores the packed nearest-vertex tables (of the static surfaces and of the
    whole mesh); a worker that reads the record back uses them instead of running the distance
    transform again, and rebuilds one when the stored one does not fit or is missing."""
    from core import icp

    art = record.artifacts["views"]
    state = load_record(record, [views]).state("views")
    target, full = state.target, state.full_target
    # the table covers the whole target: the static vertices and the points inside the room's large faces
    assert art.arrays["icp_grid"].size > 0
    assert art.meta["icp_grid"]["points"] == len(target) > int(record.mesh.static.sum())
    assert art.arrays["icp_grid_all"].size > 0 and art.meta["icp_grid_all"]["points"] == len(full) > len(target)
    version, _ = store.put(record)
    got = store.get("grid", version, methods=("views",))
    stored = got.artifacts["views"]
    np.testing.assert_array_equal(stored.arrays["icp_grid"], art.arrays["icp_grid"])
    assert stored.meta["icp_grid"] == art.meta["icp_grid"]
    np.testing.assert_array_equal(stored.arrays["icp_grid_all"], art.arrays["icp_grid_all"])

    calls = []
    original = icp.NearestGrid.__init__

    def counting(self, *a, **k):
        calls.append(1)
        original(self, *a, **k)

    monkeypatch.setattr(icp.NearestGrid, "__init__", counting)
    loaded = load_record(got, [views]).state("views")
    assert calls == []                                       # no distance transform
    # the static target's k-d tree is ready (every final fit reads it); the whole mesh's,
    # which only the grid answers for, is left to first use
    assert loaded.target._tree is not None and loaded.full_target._tree is None
    np.testing.assert_array_equal(loaded.target.grid.table, target.grid.table)
    np.testing.assert_array_equal(loaded.full_target.grid.table, full.grid.table)

    damaged = stored.arrays["icp_grid"].copy()
    damaged[len(damaged) // 2:] = 0
    rebuilt = load_record(with_array(got, "views", "icp_grid", damaged), [views]).state("views")
    assert calls == [1]                                      # built again, and the same
    np.testing.assert_array_equal(rebuilt.target.grid.table, target.grid.table)
    older = load_record(with_array(got, "views", "icp_grid_all", np.zeros(0, np.uint8), icp_grid_all=None),
                        [views]).state("views")
    assert calls == [1, 1]
    np.testing.assert_array_equal(older.full_target.grid.table, full.grid.table)


def test_stored_coarse_thumbnails_are_read_back_and_used(store, record, views, monkeypatch):
    """Registration stores the view index's coarse thumbnails; a worker that reads the record
    back compares against them without pooling the views again, and pools them itself when the
    stored ones do not fit the index (none stored, or of another view count)."""
    from methods.views import retrieve

    art = record.artifacts["views"]
    v = len(art.arrays["view_poses"])
    assert v > 0 and art.meta["views"] == v
    assert art.arrays["coarse_depth"].shape == (v, retrieve.COARSE_PIXELS)
    assert art.arrays["coarse_color"].shape == (v, retrieve.COARSE_PIXELS, 3)
    built = load_record(record, [views]).state("views").views.coarse
    version, _ = store.put(record)
    got = store.get("grid", version, methods=("views",))
    np.testing.assert_array_equal(got.artifacts["views"].arrays["coarse_depth"], art.arrays["coarse_depth"])
    np.testing.assert_array_equal(got.artifacts["views"].arrays["coarse_color"], art.arrays["coarse_color"])

    calls = []
    original = retrieve.coarse_thumbnails

    def counting(*a, **k):
        calls.append(1)
        return original(*a, **k)

    monkeypatch.setattr(retrieve, "coarse_thumbnails", counting)
    scene = load_record(got, [views]).state("views")
    assert calls == []                                       # no pooling
    for name in ("mask", "depth", "depth2", "color", "color2"):
        np.testing.assert_array_equal(getattr(scene.views.coarse, name), getattr(built, name))

    empty = with_array(with_array(got, "views", "coarse_depth", np.zeros((0, 0), np.float32)),
                       "views", "coarse_color", np.zeros((0, 0, 3), np.float32))
    empty.check()                                            # still a valid record
    short = with_array(got, "views", "coarse_depth", got.artifacts["views"].arrays["coarse_depth"][:-1])
    for stale in (empty, short):
        again = load_record(stale, [views]).state("views").views.coarse
        np.testing.assert_array_equal(again.depth, built.depth)
        np.testing.assert_array_equal(again.color, built.color)
    assert calls == [1, 1]                                   # pooled again, and the same
