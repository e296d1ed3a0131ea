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
