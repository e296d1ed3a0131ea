"""The embedded store: scenes in this process's memory (one worker only)."""
from __future__ import annotations

import threading
from typing import Any

from typing_extensions import override

from service.store.base import SceneRecord, SceneStore, VersionConflict


class MemoryStore(SceneStore):
    """Records by id behind one lock; a put swaps the whole record at once."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._scenes: dict[str, SceneRecord] = {}
        # Versions keep growing across deletes so that a cache keyed by (scene, version)
        # can never confuse a re-registered scene with the deleted one.
        self._last_version: dict[str, int] = {}

    def next_version(self, scene_id: str) -> int:
        with self._lock:
            v = self._last_version.get(scene_id, 0) + 1
            self._last_version[scene_id] = v
            return v

    def put(self, record: SceneRecord, if_absent: bool = False) -> tuple[int, bool]:
        record.check()
        for arr in record.arrays().values():
            arr.flags.writeable = False  # a stored version is never modified, only replaced
        version = self.next_version(record.scene_id)
        record.version = version
        with self._lock:
            current = self._scenes.get(record.scene_id)
            if current is not None and if_absent:
                raise VersionConflict(f"scene {record.scene_id!r} exists already")
            if current is not None and current.version > version:
                raise VersionConflict(f"scene {record.scene_id!r} version {current.version} committed first")
            self._scenes[record.scene_id] = record
        return version, current is not None

    def head(self, scene_id: str) -> dict[str, Any] | None:
        rec = self._scenes.get(scene_id)
        return None if rec is None else rec.info()

    @override
    def get(self, scene_id: str, version: int | None = None,
            methods: tuple[str, ...] | None = None) -> SceneRecord | None:
        return self._scenes.get(scene_id)

    def list(self) -> list[dict[str, Any]]:
        with self._lock:
            recs = sorted(self._scenes.values(), key=lambda r: r.scene_id)
        return [r.info() for r in recs]

    def delete(self, scene_id: str) -> bool:
        with self._lock:
            return self._scenes.pop(scene_id, None) is not None

    def ping(self) -> None:
        return None
