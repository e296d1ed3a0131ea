"""The embedded store: scenes in this process's memory (one worker only)."""
from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

from typing_extensions import override

from methods.base import Artifacts
from service.store.base import (
    CLAIM_TTL_S,
    COMMITTED,
    ClaimTaken,
    SceneRecord,
    SceneStore,
    VersionConflict,
    check_artifacts,
)


class MemoryStore(SceneStore):
    """Records by id behind one lock; a put swaps the whole record at once."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._scenes: dict[str, SceneRecord] = {}
        # Versions keep growing across deletes so that a cache keyed by (scene, version)
        # can never confuse a re-registered scene with the deleted one.
        self._last_version: dict[str, int] = {}
        # claim key -> (value, monotonic expiry)
        self._claims: dict[str, tuple[str, float]] = {}

    def next_version(self, scene_id: str) -> int:
        with self._lock:
            v = self._last_version.get(scene_id, 0) + 1
            self._last_version[scene_id] = v
            return v

    def put(self, record: SceneRecord, if_absent: bool = False, claim: str | None = None) -> tuple[int, bool]:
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
            self._take(claim)
            self._scenes[record.scene_id] = record
        return version, current is not None

    def add_artifacts(self, scene_id: str, version: int, artifacts: dict[str, Artifacts],
                      claim: str | None = None) -> dict[str, Any]:
        check_artifacts(artifacts)
        for art in artifacts.values():
            for arr in art.arrays.values():
                arr.flags.writeable = False
        with self._lock:
            current = self._scenes.get(scene_id)
            if current is None or current.version != version:
                raise VersionConflict(f"scene {scene_id!r} version {version} is no longer current")
            self._take(claim)
            # a new record object: a reader holding the old one keeps a consistent version
            self._scenes[scene_id] = dataclasses.replace(current, artifacts={**current.artifacts, **artifacts})
            return self._scenes[scene_id].info()

    def claim(self, key: str, value: str, ttl_s: int) -> str:
        with self._lock:
            held = self._held(key)
            if held is None:
                self._claims[key] = (value, time.monotonic() + ttl_s)
                return value
            return held

    def claimed(self, key: str) -> str | None:
        with self._lock:
            return self._held(key)

    def _held(self, key: str) -> str | None:
        got = self._claims.get(key)
        if got is None or got[1] < time.monotonic():
            self._claims.pop(key, None)
            return None
        return got[0]

    def _take(self, claim: str | None) -> None:
        """Under the lock: set the claim to 'committed' or raise ClaimTaken."""
        if claim is None:
            return
        held = self._held(claim)
        if held is not None:
            raise ClaimTaken(claim, held)
        self._claims[claim] = (COMMITTED, time.monotonic() + CLAIM_TTL_S)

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
