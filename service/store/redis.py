"""The shared store: scenes in Redis, readable by every worker and replica.

Key layout under the configured prefix P (scene ids are `[A-Za-z0-9_.-]`, so they cannot
inject ':' or glob characters into the key space):

    P ids                    set of current scene ids
    P seq:<id>               version counter (survives deletes, so versions never repeat)
    P ptr:<id>               JSON SceneInfo of the current version: the pointer, flipped last
    P v:<id>:<ver>:meta      JSON metadata + manifest {array: {dtype, shape, chunks}}
    P v:<id>:<ver>:a:<name>:<i>   chunk i of an array's bytes
    P claim:<key>            a job's claim: 'committed' or 'cancelled'

A registration writes its version's keys with a TTL (an unfinished one, e.g. a worker killed
mid-way, expires by itself), then one Lua script makes them permanent and flips the pointer.
The replaced version's keys get a short expiry instead of an immediate delete, so a worker
that read the old pointer a moment ago can still finish loading it.
"""
from __future__ import annotations

import json
from typing import Any

import numpy as np
import redis

from methods.base import Artifacts
from service.store.base import (
    CLAIM_TTL_S,
    COMMITTED,
    MESH_SPECS,
    OPTIONAL_MESH_SPECS,
    ClaimTaken,
    SceneRecord,
    SceneStore,
    StoreUnavailable,
    VersionConflict,
    artifact_arrays,
    artifact_meta,
    check_artifacts,
    valid_scene_id,
)

# Lua helpers shared by both scripts: the keys of one version, from its manifest.
_VERSION_KEYS = """
local function version_keys(base)
  local meta = redis.call('GET', base .. 'meta')
  local keys = {base .. 'meta'}
  if not meta then return keys end
  local manifest = cjson.decode(meta)['manifest']
  for name, spec in pairs(manifest) do
    for i = 0, tonumber(spec['chunks']) - 1 do
      table.insert(keys, base .. 'a:' .. name .. ':' .. i)
    end
  end
  return keys
end
local function expire_version(base, seconds)
  for _, k in ipairs(version_keys(base)) do redis.call('EXPIRE', k, seconds) end
end
"""

# KEYS: ptr, ids, new version keys...; ARGV: version, pointer json, scene id, grace, version
# prefix, "1" to commit only when the scene does not exist, claim key ('' for none), its ttl
_COMMIT = _VERSION_KEYS + """
local cur = redis.call('GET', KEYS[1])
local curv = 0
if cur then curv = tonumber(cjson.decode(cur)['version']) end
if cur and ARGV[6] == '1' then return -2 end
if curv >= tonumber(ARGV[1]) then return -1 end
if ARGV[7] ~= '' then
  local held = redis.call('GET', ARGV[7])
  if held then return {'claimed', held} end
  redis.call('SET', ARGV[7], 'committed', 'EX', tonumber(ARGV[8]))
end
for i = 3, #KEYS do redis.call('PERSIST', KEYS[i]) end
redis.call('SET', KEYS[1], ARGV[2])
redis.call('SADD', KEYS[2], ARGV[3])
if curv > 0 then expire_version(ARGV[5] .. curv .. ':', tonumber(ARGV[4])) end
return curv
"""

# KEYS: ptr, ids; ARGV: scene id, grace, version prefix
_DELETE = _VERSION_KEYS + """
local cur = redis.call('GET', KEYS[1])
if not cur then return 0 end
local curv = tonumber(cjson.decode(cur)['version'])
redis.call('DEL', KEYS[1])
redis.call('SREM', KEYS[2], ARGV[1])
expire_version(ARGV[3] .. curv .. ':', tonumber(ARGV[2]))
return 1
"""


class RedisStore(SceneStore):
    """SceneStore on a Redis server shared by all workers."""

    def __init__(self, url: str, prefix: str = "reloc:", timeout_s: float = 3.0,
                 chunk_bytes: int = 8 * 1024 * 1024, grace_s: int = 60, pending_ttl_s: int = 900) -> None:
        self.prefix = prefix
        self.chunk_bytes = int(chunk_bytes)
        self.grace_s = int(grace_s)
        self.pending_ttl_s = int(pending_ttl_s)
        self._r = redis.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s,
                                       health_check_interval=30)
        self._commit = self._r.register_script(_COMMIT)
        self._delete = self._r.register_script(_DELETE)

    # ------------------------------------------------------------------ keys
    def _ptr(self, scene_id: str) -> str:
        # The API validates ids already; checking here too keeps any caller inside the key space.
        if not valid_scene_id(scene_id):
            raise ValueError(f"invalid scene id {scene_id!r}")
        return f"{self.prefix}ptr:{scene_id}"

    def _ids(self) -> str:
        return f"{self.prefix}ids"

    def _claim(self, key: str) -> str:
        return f"{self.prefix}claim:{key}"

    def _base(self, scene_id: str, version: int) -> str:
        return f"{self.prefix}v:{scene_id}:{version}:"

    # ------------------------------------------------------------------ API
    def _write_pending(self, base: str, arrays: dict[str, np.ndarray]) -> tuple[dict[str, dict[str, Any]], list[str]]:
        """Write arrays' chunks under a version's key base with the pending TTL; returns their
        manifest entries and keys."""
        manifest: dict[str, dict[str, Any]] = {}
        keys: list[str] = []
        pipe = self._r.pipeline(transaction=False)
        for name, arr in arrays.items():
            data = np.ascontiguousarray(arr).tobytes()
            chunks = [data[i:i + self.chunk_bytes] for i in range(0, len(data), self.chunk_bytes)] or [b""]
            manifest[name] = {"dtype": str(arr.dtype), "shape": list(arr.shape), "chunks": len(chunks)}
            for i, chunk in enumerate(chunks):
                key = f"{base}a:{name}:{i}"
                pipe.set(key, chunk, ex=self.pending_ttl_s)
                keys.append(key)
            if len(pipe) >= 8:
                pipe.execute()
        pipe.execute()
        return manifest, keys

    def put(self, record: SceneRecord, if_absent: bool = False, claim: str | None = None) -> tuple[int, bool]:
        record.check()
        self._ptr(record.scene_id)
        with unavailable_as_error():
            version = int(self._r.incr(f"{self.prefix}seq:{record.scene_id}"))
            record.version = version
            base = self._base(record.scene_id, version)
            manifest, keys = self._write_pending(base, record.arrays())
            meta = {**record.meta(), "manifest": manifest}
            self._r.set(f"{base}meta", json.dumps(meta), ex=self.pending_ttl_s)
            keys.append(f"{base}meta")
            previous = self._commit(
                keys=[self._ptr(record.scene_id), self._ids(), *keys],
                args=[version, json.dumps(record.info()), record.scene_id, self.grace_s,
                      f"{self.prefix}v:{record.scene_id}:", "1" if if_absent else "0",
                      self._claim(claim) if claim else "", CLAIM_TTL_S])
        if isinstance(previous, list):
            raise ClaimTaken(claim or "", previous[1].decode())
        previous = int(previous)
        if previous == -2:
            raise VersionConflict(f"scene {record.scene_id!r} exists already")
        if previous < 0:
            raise VersionConflict(f"a newer registration of scene {record.scene_id!r} committed first")
        return version, previous > 0

    def add_artifacts(self, scene_id: str, version: int, artifacts: dict[str, Artifacts],
                      claim: str | None = None) -> dict[str, Any]:
        check_artifacts(artifacts)
        ptr, base = self._ptr(scene_id), self._base(scene_id, version)
        arrays = {k: v for method, art in artifacts.items() for k, v in artifact_arrays(method, art).items()}
        with unavailable_as_error():
            manifest, keys = self._write_pending(base, arrays)
            # an optimistic transaction: the pointer, the manifest and the claim unchanged from
            # the read to the write, or read again
            with self._r.pipeline() as pipe:
                while True:
                    try:
                        claim_key = self._claim(claim) if claim else None
                        pipe.watch(ptr, f"{base}meta", *([claim_key] if claim_key else []))
                        current = pipe.get(ptr)
                        if current is None or int(json.loads(current)["version"]) != version:
                            raise VersionConflict(f"scene {scene_id!r} version {version} is no longer current")
                        held = pipe.get(claim_key) if claim_key else None
                        if held is not None:
                            raise ClaimTaken(claim or "", held.decode())
                        meta = json.loads(pipe.get(f"{base}meta"))
                        meta["manifest"].update(manifest)
                        meta["artifacts"].update({m: artifact_meta(a) for m, a in artifacts.items()})
                        meta["methods"] = sorted(meta["artifacts"])
                        info = {**json.loads(current), "methods": meta["methods"]}
                        pipe.multi()
                        for key in keys:
                            pipe.persist(key)
                        pipe.set(f"{base}meta", json.dumps(meta))
                        pipe.set(ptr, json.dumps(info))
                        if claim_key:
                            pipe.set(claim_key, COMMITTED, ex=CLAIM_TTL_S)
                        pipe.execute()
                        return info
                    except redis.WatchError:
                        continue

    def claim(self, key: str, value: str, ttl_s: int) -> str:
        with unavailable_as_error():
            if self._r.set(self._claim(key), value, nx=True, ex=max(1, int(ttl_s))):
                return value
            held = self._r.get(self._claim(key))
        return value if held is None else held.decode()

    def claimed(self, key: str) -> str | None:
        with unavailable_as_error():
            held = self._r.get(self._claim(key))
        return None if held is None else held.decode()

    def head(self, scene_id: str) -> dict[str, Any] | None:
        with unavailable_as_error():
            raw = self._r.get(self._ptr(scene_id))
        return None if raw is None else json.loads(raw)

    def get(self, scene_id: str, version: int | None = None,
            methods: tuple[str, ...] | None = None) -> SceneRecord | None:
        # A version can expire between reading the pointer and reading its chunks (it was
        # replaced more than grace_s ago); then follow the pointer again.
        for _ in range(4):
            if version is None:
                info = self.head(scene_id)
                if info is None:
                    return None
                version = int(info["version"])
            record = self._read_version(scene_id, version, methods)
            if record is not None:
                return record
            version = None
        raise StoreUnavailable(f"scene {scene_id!r} kept changing while it was read")

    def _read_version(self, scene_id: str, version: int,
                      methods: tuple[str, ...] | None = None) -> SceneRecord | None:
        self._ptr(scene_id)
        base = self._base(scene_id, version)
        with unavailable_as_error():
            raw = self._r.get(f"{base}meta")
            if raw is None:
                return None
            meta = json.loads(raw)
            arrays: dict[str, np.ndarray] = {}
            for name, spec in meta["manifest"].items():
                method = name.partition(".")[0] if "." in name else None
                if method is None and name not in MESH_SPECS and name not in OPTIONAL_MESH_SPECS:
                    continue
                if method is not None and methods is not None and method not in methods:
                    continue
                arr = self._read_array(f"{base}a:{name}:", spec)
                if arr is None:
                    return None
                arrays[name] = arr
        return SceneRecord.from_parts(meta, arrays)

    def _read_array(self, key_base: str, spec: dict[str, Any]) -> np.ndarray | None:
        """The array of a manifest entry, filled chunk group by chunk group (peak memory stays
        near one copy); None when a chunk is missing (the version expired meanwhile)."""
        out = np.empty(spec["shape"], dtype=spec["dtype"])
        flat = out.reshape(-1).view(np.uint8)
        pos, keys = 0, [f"{key_base}{i}" for i in range(spec["chunks"])]
        for start in range(0, len(keys), 4):
            for chunk in self._r.mget(keys[start:start + 4]):
                if chunk is None or pos + len(chunk) > flat.size:
                    return None
                flat[pos:pos + len(chunk)] = np.frombuffer(chunk, dtype=np.uint8)
                pos += len(chunk)
        if pos != flat.size:
            return None
        out.flags.writeable = False
        return out

    def list(self) -> list[dict[str, Any]]:
        with unavailable_as_error():
            ids = sorted(x.decode() for x in self._r.smembers(self._ids()))
            raws = self._r.mget([self._ptr(i) for i in ids]) if ids else []
        return [json.loads(r) for r in raws if r is not None]

    def delete(self, scene_id: str) -> bool:
        with unavailable_as_error():
            return bool(self._delete(keys=[self._ptr(scene_id), self._ids()],
                                     args=[scene_id, self.grace_s, f"{self.prefix}v:{scene_id}:"]))

    def ping(self) -> None:
        with unavailable_as_error():
            self._r.ping()

    def close(self) -> None:
        self._r.close()

    def purge(self) -> int:
        """Delete every key under this store's prefix (tests and tear-down); returns the count."""
        n = 0
        with unavailable_as_error():
            for key in self._r.scan_iter(match=f"{glob_escape(self.prefix)}*", count=500):
                n += int(self._r.delete(key))
        return n


def glob_escape(s: str) -> str:
    return "".join(f"\\{c}" if c in "*?[]\\" else c for c in s)


class unavailable_as_error:
    """Context manager turning redis connection errors and timeouts into StoreUnavailable."""

    def __enter__(self) -> None:
        return None

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc is not None and isinstance(exc, (redis.ConnectionError, redis.TimeoutError)):
            raise StoreUnavailable(f"scene store unreachable: {type(exc).__name__}") from exc
        return False
