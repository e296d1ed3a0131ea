"""Scene stores: the interface, the in-memory and Redis implementations, the worker cache."""
from __future__ import annotations

from service.settings import Settings
from service.store.base import SceneRecord, SceneStore, StoreUnavailable, VersionConflict, valid_scene_id
from service.store.cache import SceneCache
from service.store.memory import MemoryStore

__all__ = ["SceneRecord", "SceneStore", "StoreUnavailable", "VersionConflict", "valid_scene_id",
           "SceneCache", "MemoryStore", "open_store"]


def open_store(settings: Settings) -> SceneStore:
    """The store the settings name (`memory` or `redis`)."""
    if settings.store == "redis":
        from service.store.redis import RedisStore

        return RedisStore(settings.redis_url, prefix=settings.redis_prefix, timeout_s=settings.redis_timeout_s)
    return MemoryStore()
