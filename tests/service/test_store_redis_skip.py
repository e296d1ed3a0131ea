"""A worker that does not need the embeddings does not read them from Redis."""
from __future__ import annotations

import uuid

import numpy as np

from service.store.redis import RedisStore


def test_redis_get_skips_embeddings(redis_url, bundles, room):
    from service.scene.registration import prepare_scene

    bundle = next(iter(bundles.values()))
    record = prepare_scene(room.vertices, room.faces, room.colors, room.semantic, room.movable,
                           np.array([0.0, 0.0, 1.0]), bundle, scene_id="skip")
    store = RedisStore(redis_url, prefix=f"test-skip-{uuid.uuid4().hex[:8]}:")
    version, _ = store.put(record)
    full = store.get("skip", version)
    lean = store.get("skip", version, skip=("embeddings",))
    assert full.embeddings.shape == record.embeddings.shape and full.embeddings.shape[1] > 0
    assert lean.embeddings.shape == (len(record.vertices), 0)
    np.testing.assert_array_equal(lean.view_depth, record.view_depth)
    np.testing.assert_array_equal(lean.static, record.static)
    store.delete("skip")


def test_redis_get_keeps_embeddings_of_a_scene_without_views(redis_url, bundles, room):
    from service.scene.registration import prepare_scene

    bundle = next(iter(bundles.values()))
    record = prepare_scene(room.vertices, room.faces, room.colors, room.semantic, room.movable,
                           np.array([0.0, 0.0, 1.0]), bundle, scene_id="noviews", views=None)
    store = RedisStore(redis_url, prefix=f"test-skip-{uuid.uuid4().hex[:8]}:")
    version, _ = store.put(record)
    got = store.get("noviews", version, skip=("embeddings",))
    np.testing.assert_array_equal(got.embeddings, record.embeddings)
    store.delete("noviews")


def test_stored_icp_grid_is_read_back_and_used(redis_url, bundles, room, monkeypatch):
    """Registration stores the packed nearest-vertex tables (of the static surfaces and of the
    whole mesh); a worker that reads the record back uses them instead of running the distance
    transform again, and rebuilds one when the stored one does not fit or is missing (a record
    stored before the whole mesh's table existed)."""
    from core import icp
    from service.scene.registration import PreparedScene, prepare_scene

    bundle = next(iter(bundles.values()))
    record = prepare_scene(room.vertices, room.faces, room.colors, room.semantic, room.movable,
                           np.array([0.0, 0.0, 1.0]), bundle, scene_id="grid")
    target = PreparedScene.from_record(record).icp_target
    # the table covers the whole target: the static vertices and the points inside the room's large faces
    assert record.icp_grid.size > 0 and record.extra["icp_grid"]["points"] == len(target) > int(record.static.sum())
    built = target.grid
    full = PreparedScene.from_record(record).full_target
    assert record.icp_grid_all.size > 0 and record.extra["icp_grid_all"]["points"] == len(full) > len(target)
    store = RedisStore(redis_url, prefix=f"test-grid-{uuid.uuid4().hex[:8]}:")
    version, _ = store.put(record)
    got = store.get("grid", version, skip=("embeddings",))
    np.testing.assert_array_equal(got.icp_grid, record.icp_grid)
    assert got.extra["icp_grid"] == record.extra["icp_grid"]
    np.testing.assert_array_equal(got.icp_grid_all, record.icp_grid_all)

    calls = []
    original = icp.NearestGrid.__init__

    def counting(self, *a, **k):
        calls.append(1)
        original(self, *a, **k)

    monkeypatch.setattr(icp.NearestGrid, "__init__", counting)
    scene = PreparedScene.from_record(got, keep_embeddings=False)
    assert calls == []                                       # no distance transform
    # the static target's k-d tree is ready (every final fit reads it); the whole mesh's,
    # which only the grid answers for, is left to first use
    assert scene.icp_target._tree is not None and scene.full_target._tree is None
    np.testing.assert_array_equal(scene.icp_target.grid.table, built.table)
    np.testing.assert_array_equal(scene.full_target.grid.table, full.grid.table)

    damaged = got.icp_grid.copy()
    damaged[len(damaged) // 2:] = 0
    import dataclasses
    rebuilt = PreparedScene.from_record(dataclasses.replace(got, icp_grid=damaged))
    assert calls == [1]                                      # built again, and the same
    np.testing.assert_array_equal(rebuilt.icp_target.grid.table, built.table)
    older = PreparedScene.from_record(dataclasses.replace(got, icp_grid_all=np.zeros(0, np.uint8)))
    assert calls == [1, 1]
    np.testing.assert_array_equal(older.full_target.grid.table, full.grid.table)
    store.delete("grid")


def test_stored_coarse_thumbnails_are_read_back_and_used(redis_url, bundles, room, monkeypatch):
    """Registration stores the view index's coarse thumbnails; a worker that reads the record
    back compares against them without pooling the views again, and pools them itself for a
    record without them (stored before they existed) or with a format it does not know."""
    import dataclasses

    from methods.views import retrieve
    from service.scene.registration import COARSE_FORMAT, PreparedScene, prepare_scene

    bundle = next(iter(bundles.values()))
    record = prepare_scene(room.vertices, room.faces, room.colors, room.semantic, room.movable,
                           np.array([0.0, 0.0, 1.0]), bundle, scene_id="coarse")
    v = len(record.view_poses)
    assert v > 0 and record.extra["view_coarse"] == COARSE_FORMAT
    assert record.view_coarse_depth.shape == (v, retrieve.COARSE_PIXELS)
    assert record.view_coarse_color.shape == (v, retrieve.COARSE_PIXELS, 3)
    built = PreparedScene.from_record(record).views.coarse
    store = RedisStore(redis_url, prefix=f"test-coarse-{uuid.uuid4().hex[:8]}:")
    version, _ = store.put(record)
    got = store.get("coarse", version, skip=("embeddings",))
    np.testing.assert_array_equal(got.view_coarse_depth, record.view_coarse_depth)
    np.testing.assert_array_equal(got.view_coarse_color, record.view_coarse_color)

    calls = []
    original = retrieve.coarse_thumbnails

    def counting(*a, **k):
        calls.append(1)
        return original(*a, **k)

    monkeypatch.setattr(retrieve, "coarse_thumbnails", counting)
    scene = PreparedScene.from_record(got, keep_embeddings=False)
    assert calls == []                                       # no pooling
    for name in ("mask", "depth", "depth2", "color", "color2"):
        np.testing.assert_array_equal(getattr(scene.views.coarse, name), getattr(built, name))

    old = dataclasses.replace(got, view_coarse_depth=np.zeros((0, 0), np.float32),
                              view_coarse_color=np.zeros((0, 0, 3), np.float32),
                              extra={k: x for k, x in got.extra.items() if k != "view_coarse"})
    old.check()                                              # a record from before still loads
    other = dataclasses.replace(got, view_coarse_depth=np.zeros_like(got.view_coarse_depth),
                                extra={**got.extra, "view_coarse": COARSE_FORMAT + 1})
    for stale in (old, other):
        again = PreparedScene.from_record(stale, keep_embeddings=False).views.coarse
        np.testing.assert_array_equal(again.depth, built.depth)
        np.testing.assert_array_equal(again.color, built.color)
    assert calls == [1, 1]                                   # pooled again, and the same
    store.delete("coarse")


def test_record_check_refuses_coarse_thumbnails_of_another_view_count(bundles, room):
    import dataclasses

    import pytest

    from service.scene.registration import prepare_scene

    bundle = next(iter(bundles.values()))
    record = prepare_scene(room.vertices, room.faces, room.colors, room.semantic, room.movable,
                           np.array([0.0, 0.0, 1.0]), bundle, scene_id="coarse-check")
    with pytest.raises(ValueError, match="view_coarse_depth"):
        dataclasses.replace(record, view_coarse_depth=record.view_coarse_depth[:-1]).check()
    with pytest.raises(ValueError, match="view_coarse_color must be float32"):
        dataclasses.replace(record, view_coarse_color=record.view_coarse_color.astype(np.float16)).check()
