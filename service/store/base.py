"""What the store keeps of a registered scene, and the interface every store implements.

A record is the mesh plus one opaque artifact map per method (`methods.base.Artifacts`): the
store holds plain arrays and JSON metadata and knows nothing of methods, models or HTTP. A
scene is written once per version: a replacement writes a new version and flips the scene's
pointer to it, so a reader sees one whole version or another, never a mix. The one change a
version takes is more methods (`add_artifacts`, the learn job's result): their arrays are
written before the manifest that names them, so a reader sees the version with or without
them, and what it already read stays valid.

Jobs commit through claims: a write may carry a claim key that it sets to 'committed' in the
same atomic step, and a cancellation sets the same key to 'cancelled' first (`claim`), so a
job's result lands whole or a cancelled job leaves the scene as it was, never both.
"""
from __future__ import annotations

import abc
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from core.mesh import MeshArrays
from methods.base import Artifacts

SCENE_ID_PATTERN = r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]{0,63}$"
_SCENE_ID_RE = re.compile(SCENE_ID_PATTERN)
# The layout of a record's metadata; a record of another layout reads back with no methods.
RECORD_FORMAT = 2

# name -> (dtype, trailing shape) of the mesh arrays every record has, one row per vertex
# but the faces.
MESH_SPECS: dict[str, tuple[str, tuple[int, ...]]] = {
    "vertices": ("float32", (3,)),
    "faces": ("int32", (3,)),
    "normals": ("float32", (3,)),
    "colors": ("uint8", (3,)),
    "static": ("bool", ()),
}
# mesh arrays a record has when the registration had them (semantic classes: the methods that
# learn after the registration read them)
OPTIONAL_MESH_SPECS: dict[str, tuple[str, tuple[int, ...]]] = {"semantic_colors": ("uint8", (3,))}
_NAME_RE = re.compile(r"^[A-Za-z0-9_]+$")
COMMITTED, CANCELLED = "committed", "cancelled"
# how long a committed claim is remembered: longer than a job's retries can run
CLAIM_TTL_S = 7 * 24 * 3600


def artifact_key(method: str, name: str) -> str:
    """The store's name of array `name` of `method`'s artifacts."""
    return f"{method}.{name}"


class StoreUnavailable(RuntimeError):
    """The backing store cannot be reached (Redis down, timeout)."""


class VersionConflict(RuntimeError):
    """A newer registration of the same scene committed first; this one was discarded."""


class ClaimTaken(RuntimeError):
    """The write's claim was set already: `value` is 'cancelled' (the job was cancelled; nothing
    was written) or 'committed' (an earlier run of the same job wrote its result)."""

    def __init__(self, key: str, value: str) -> None:
        super().__init__(f"claim {key!r} is {value!r}")
        self.value = value


def valid_scene_id(scene_id: str) -> bool:
    return bool(_SCENE_ID_RE.match(scene_id))


@dataclass
class SceneRecord:
    """Everything kept of one version of a registered scene.

    mesh: the registered mesh (`core.mesh.MeshArrays`); model: the
    installed model named at registration; artifacts: method name -> that method's artifacts
    (a method whose artifacts were not read back has an entry with no arrays);
    registered_at: ISO 8601 UTC; version is 0 until the store assigns one.
    """

    scene_id: str
    model: str
    mesh: MeshArrays
    registered_at: str
    artifacts: dict[str, Artifacts] = field(default_factory=dict)
    version: int = 0

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array by its store name: the mesh's, then each method's."""
        out = {name: getattr(self.mesh, name) for name in MESH_SPECS}
        out.update({name: getattr(self.mesh, name) for name in OPTIONAL_MESH_SPECS
                    if getattr(self.mesh, name) is not None})
        for method, art in self.artifacts.items():
            out.update(artifact_arrays(method, art))
        return out

    def info(self) -> dict[str, Any]:
        """The public SceneInfo of this version."""
        return {
            "scene_id": self.scene_id,
            "version": int(self.version),
            "vertices": int(len(self.mesh.vertices)),
            "faces": int(len(self.mesh.faces)),
            "static_vertices": int(np.count_nonzero(self.mesh.static)),
            "registered_at": self.registered_at,
            "model": self.model,
            "up": [float(x) for x in self.mesh.up],
            "methods": sorted(self.artifacts),
            "learning": None,
        }

    def meta(self) -> dict[str, Any]:
        """JSON-able metadata: the info plus what rebuilding the record needs."""
        return {**self.info(), "format": RECORD_FORMAT,
                "artifacts": {m: artifact_meta(a) for m, a in self.artifacts.items()}}

    @classmethod
    def from_parts(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> SceneRecord:
        """The record of `meta` and the arrays read back (artifact arrays not read back are
        left out of their method's entry)."""
        mesh = MeshArrays(*(arrays[name] for name in MESH_SPECS), up=np.asarray(meta["up"], np.float64),
                          semantic_colors=arrays.get("semantic_colors"))
        artifacts: dict[str, Artifacts] = {}
        if meta.get("format") == RECORD_FORMAT:
            for method, spec in meta.get("artifacts", {}).items():
                got = {n: arrays[artifact_key(method, n)] for n in spec["arrays"] if artifact_key(method, n) in arrays}
                artifacts[method] = Artifacts(got, dict(spec.get("meta", {})), int(spec.get("format", 1)))
        return cls(meta["scene_id"], meta["model"], mesh, meta["registered_at"], artifacts, int(meta["version"]))

    def check(self) -> None:
        """Raise ValueError when the mesh arrays disagree with MESH_SPECS or with each other,
        or an artifact's name cannot be a store key."""
        n = len(self.mesh.vertices)
        for name, (dtype, tail) in {**MESH_SPECS, **OPTIONAL_MESH_SPECS}.items():
            arr = getattr(self.mesh, name)
            if arr is None and name in OPTIONAL_MESH_SPECS:
                continue
            if arr.dtype != np.dtype(dtype):
                raise ValueError(f"{name} must be {dtype}, got {arr.dtype}")
            if arr.shape[1:] != tail:
                raise ValueError(f"{name} must have trailing shape {tail}, got {arr.shape}")
            if name != "faces" and len(arr) != n:
                raise ValueError(f"{name} has {len(arr)} rows, vertices {n}")
        check_artifacts(self.artifacts)


def check_artifacts(artifacts: dict[str, Artifacts]) -> None:
    for method, art in artifacts.items():
        for name in (method, *art.arrays):
            if not _NAME_RE.match(name):
                raise ValueError(f"artifact name {name!r} must be letters, digits and '_'")


def artifact_arrays(method: str, art: Artifacts) -> dict[str, np.ndarray]:
    """The arrays of one method's artifacts by their store names."""
    return {artifact_key(method, name): arr for name, arr in art.arrays.items()}


def artifact_meta(art: Artifacts) -> dict[str, Any]:
    return {"format": art.format, "meta": art.meta, "arrays": sorted(art.arrays)}


class SceneStore(abc.ABC):
    """Versioned scenes by id. Methods block (Redis I/O); call them off the event loop."""

    @abc.abstractmethod
    def put(self, record: SceneRecord, if_absent: bool = False, claim: str | None = None) -> tuple[int, bool]:
        """Store `record` as the scene's next version and make it current atomically.

        Sets record.version; returns (version, replaced) where replaced tells whether an older
        version was current. Raises VersionConflict when a newer version committed first, or
        with if_absent when the scene exists (several workers registering the sample at once);
        ClaimTaken, writing nothing, when `claim` is set already (else it is set to 'committed'
        with the write).
        """

    @abc.abstractmethod
    def add_artifacts(self, scene_id: str, version: int, artifacts: dict[str, Artifacts],
                      claim: str | None = None) -> dict[str, Any]:
        """Add methods' artifacts to `version` while it is the scene's current version;
        returns its new SceneInfo. VersionConflict (nothing written) when the scene is gone or
        another version is current; ClaimTaken as in put."""

    @abc.abstractmethod
    def claim(self, key: str, value: str, ttl_s: int) -> str:
        """Set `key` to `value` unless it is set; the value it has now (`value` when this call
        set it). Claims expire after ttl_s."""

    @abc.abstractmethod
    def claimed(self, key: str) -> str | None:
        """The value of claim `key`, None when unset."""

    @abc.abstractmethod
    def head(self, scene_id: str) -> dict[str, Any] | None:
        """SceneInfo of the current version (one cheap read), None when absent."""

    @abc.abstractmethod
    def get(self, scene_id: str, version: int | None = None,
            methods: tuple[str, ...] | None = None) -> SceneRecord | None:
        """The record of `version` (default: the current one). When that version was replaced
        meanwhile, the current one is returned instead; None when the scene is gone.
        methods: the methods whose artifact arrays the caller reads (None: all); a store may
        leave the others' arrays unread."""

    @abc.abstractmethod
    def list(self) -> list[dict[str, Any]]:
        """SceneInfo of every current scene, sorted by id."""

    @abc.abstractmethod
    def delete(self, scene_id: str) -> bool:
        """Remove the scene; False when it did not exist."""

    @abc.abstractmethod
    def ping(self) -> None:
        """Raise StoreUnavailable when the store cannot answer."""

    def close(self) -> None:
        """Release connections (a concrete no-op by default: a store without any keeps it)."""
        return None
