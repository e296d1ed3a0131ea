"""Per-worker bounded LRU of prepared scenes keyed by (scene id, version, methods).

Every request asks the store for the scene's current version (one small read) and uses the
cached prepared scene of exactly that version and set of methods (a learn job adds methods to
a version), so a replacement made through any worker is
seen by every worker on its next request, and a request never mixes two versions.
"""
from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Generic, TypeVar

from service.store.base import SceneRecord, SceneStore, StoreUnavailable

T = TypeVar("T")
log = logging.getLogger("reloc.cache")


class SceneCache(Generic[T]):
    """`get(scene_id)` -> (prepared, version, stale) or None when the scene does not exist.

    build: SceneRecord -> the prepared per-worker object (built outside the lock, once per key).
    stale is True when the store was unreachable and the newest cached version was served.
    """

    def __init__(self, store: SceneStore, build: Callable[[SceneRecord], T], capacity: int = 8,
                 methods: tuple[str, ...] | None = None) -> None:
        """methods: those whose artifacts the builder reads (see SceneStore.get)."""
        self.store, self.build, self.capacity = store, build, max(1, int(capacity))
        self.methods = methods
        self._lock = threading.Lock()
        self._items: OrderedDict[tuple[str, int, tuple[str, ...]], T] = OrderedDict()
        self._building: dict[tuple[str, int, tuple[str, ...]], threading.Lock] = {}
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._items)

    def get(self, scene_id: str) -> tuple[T, int, bool] | None:
        try:
            info = self.store.head(scene_id)
        except StoreUnavailable:
            fallback = self._newest(scene_id)
            if fallback is None:
                raise
            log.warning("store unreachable, serving cached scene", extra={"scene_id": scene_id,
                                                                          "version": fallback[1]})
            return fallback[0], fallback[1], True
        if info is None:
            self.forget(scene_id)
            return None
        key = (scene_id, int(info["version"]), tuple(info.get("methods", ())))
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                self.hits += 1
                return self._items[key], key[1], False
            gate = self._building.setdefault(key, threading.Lock())
        try:
            with gate:  # one build per key; concurrent requests for it wait for that one
                with self._lock:
                    if key in self._items:
                        self.hits += 1
                        return self._items[key], key[1], False
                self.misses += 1
                record = self.store.get(scene_id, key[1], methods=self.methods)
                if record is None:
                    return None
                prepared = self.build(record)
                got = (scene_id, record.version, tuple(sorted(record.artifacts)))
                with self._lock:
                    for old in [k for k in self._items if k[0] == scene_id and k != got and k[1] <= got[1]]:
                        del self._items[old]
                    self._items[got] = prepared
                    self._items.move_to_end(got)
                    while len(self._items) > self.capacity:
                        self._items.popitem(last=False)
                return prepared, got[1], False
        finally:
            with self._lock:
                self._building.pop(key, None)

    def forget(self, scene_id: str) -> None:
        with self._lock:
            for k in [k for k in self._items if k[0] == scene_id]:
                del self._items[k]

    def _newest(self, scene_id: str) -> tuple[T, int] | None:
        with self._lock:
            versions = [(k[1], v) for k, v in self._items.items() if k[0] == scene_id]
        if not versions:
            return None
        version, prepared = max(versions, key=lambda x: x[0])
        return prepared, version
