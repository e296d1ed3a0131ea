"""What the store keeps of a registered scene, and the interface every store implements.

The store holds plain arrays and JSON metadata; it knows nothing of models or HTTP. A scene is
written once per version and never modified: a replacement writes a new version and flips
the scene's pointer to it, so a reader sees one whole version or another, never a mix.
"""
from __future__ import annotations

import abc
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

SCENE_ID_PATTERN = r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]{0,63}$"
_SCENE_ID_RE = re.compile(SCENE_ID_PATTERN)

# name -> (dtype, trailing shape or None when the width is free) of every array of a record.
ARRAY_SPECS: dict[str, tuple[str, tuple[int, ...] | None]] = {
    "vertices": ("float32", (3,)),
    "faces": ("int32", (3,)),
    "normals": ("float32", (3,)),
    "colors": ("uint8", (3,)),
    "static": ("bool", ()),
    "embeddings": ("float16", None),
    # the view index (service/scene/views.py), one row per rendered view; empty when none
    "view_poses": ("float32", (4, 4)),
    "view_depth": ("float16", None),
    "view_color": ("int8", None),
    # the view index's 8 x 6 thumbnails of the first retrieval pass, float32 as the worker
    # uses them (service.pipeline.retrieve.coarse_thumbnails; their format in
    # extra["view_coarse"]); empty when none: workers then pool them themselves
    "view_coarse_depth": ("float32", None),
    "view_coarse_color": ("float32", None),
    # the ICP target's nearest-vertex table, packed (service.pipeline.icp.NearestGrid.pack; its
    # layout is in extra["icp_grid"]); empty when none: workers then build it themselves
    "icp_grid": ("uint8", ()),
    # the same of the whole mesh, movable objects too (extra["icp_grid_all"]); empty when the
    # scene has no movable vertex (the table above is then the whole mesh's) or none was stored
    "icp_grid_all": ("uint8", ()),
}
PER_VERTEX = ("vertices", "normals", "colors", "static", "embeddings")
PER_VIEW = ("view_poses", "view_depth", "view_color")
COARSE_VIEW = ("view_coarse_depth", "view_coarse_color")  # per view, or empty


def no_views() -> dict[str, np.ndarray]:
    """The empty view index of a record registered without one."""
    return {"view_poses": np.zeros((0, 4, 4), np.float32), "view_depth": np.zeros((0, 0), np.float16),
            "view_color": np.zeros((0, 0, 3), np.int8)}


class StoreUnavailable(RuntimeError):
    """The backing store cannot be reached (Redis down, timeout)."""


class VersionConflict(RuntimeError):
    """A newer registration of the same scene committed first; this one was discarded."""


def valid_scene_id(scene_id: str) -> bool:
    return bool(_SCENE_ID_RE.match(scene_id))


@dataclass
class SceneRecord:
    """Everything kept of one version of a registered scene.

    vertices: (N, 3) float32 metres, world (mesh) frame; faces: (M, 3) int32;
    normals: (N, 3) float32 unit, world frame; colors: (N, 3) uint8 appearance;
    static: (N,) bool, False for vertices of movable classes (they never vote for a pose);
    embeddings: (N, D) float16 mesh-encoder output (D = 768 for the full model);
    center (3,) float64 and scale (metres per unit) of the [-1, 1] normalisation;
    up (3,) float64 unit, against gravity, world frame;
    view_poses (V, 4, 4), view_depth (V, P), view_color (V, P, 3): the view index
    (`service.scene.views.ViewIndex`), V = 0 when the scene has none;
    view_coarse_depth (V, p), view_coarse_color (V, p, 3): the view index's coarse thumbnails
    (V = 0 when not stored);
    icp_grid: (B,) uint8, the packed nearest-vertex table of the static vertices (empty when
    none); icp_grid_all: the same of every vertex (empty when none, or when no vertex is
    movable). A record stored before these existed reads back without them.
    version is 0 until the store assigns one.
    """

    scene_id: str
    model: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    static: np.ndarray
    embeddings: np.ndarray
    center: np.ndarray
    scale: float
    up: np.ndarray
    registered_at: str
    version: int = 0
    extra: dict[str, Any] = field(default_factory=dict)
    view_poses: np.ndarray = field(default_factory=lambda: no_views()["view_poses"])
    view_depth: np.ndarray = field(default_factory=lambda: no_views()["view_depth"])
    view_color: np.ndarray = field(default_factory=lambda: no_views()["view_color"])
    view_coarse_depth: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    view_coarse_color: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3), np.float32))
    icp_grid: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint8))
    icp_grid_all: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint8))

    def arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in ARRAY_SPECS}

    def info(self) -> dict[str, Any]:
        """The public SceneInfo of this version."""
        return {
            "scene_id": self.scene_id,
            "version": int(self.version),
            "vertices": int(len(self.vertices)),
            "faces": int(len(self.faces)),
            "static_vertices": int(np.count_nonzero(self.static)),
            "registered_at": self.registered_at,
            "model": self.model,
            "up": [float(x) for x in self.up],
            "embedding_dim": int(self.embeddings.shape[1]) if self.embeddings.ndim == 2 else 0,
            "views": int(len(self.view_poses)),
        }

    def meta(self) -> dict[str, Any]:
        """JSON-able metadata: the info plus what rebuilding the record needs."""
        return {**self.info(), "center": [float(x) for x in self.center], "scale": float(self.scale),
                "extra": self.extra}

    @classmethod
    def from_parts(cls, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> "SceneRecord":
        return cls(
            scene_id=meta["scene_id"], model=meta["model"], registered_at=meta["registered_at"],
            version=int(meta["version"]), center=np.asarray(meta["center"], np.float64),
            scale=float(meta["scale"]), up=np.asarray(meta["up"], np.float64),
            extra=dict(meta.get("extra", {})), **arrays,
        )

    def check(self) -> None:
        """Raise ValueError when the arrays disagree with ARRAY_SPECS or with each other."""
        n = len(self.vertices)
        for name, (dtype, tail) in ARRAY_SPECS.items():
            arr = getattr(self, name)
            if arr.dtype != np.dtype(dtype):
                raise ValueError(f"{name} must be {dtype}, got {arr.dtype}")
            if tail is not None and arr.shape[1:] != tail:
                raise ValueError(f"{name} must have trailing shape {tail}, got {arr.shape}")
            if name in PER_VERTEX and len(arr) != n:
                raise ValueError(f"{name} has {len(arr)} rows, vertices {n}")
        v = len(self.view_poses)
        for name in PER_VIEW:
            if len(getattr(self, name)) != v:
                raise ValueError(f"{name} has {len(getattr(self, name))} rows, view_poses {v}")
        for name in COARSE_VIEW:
            if len(getattr(self, name)) not in (0, v):
                raise ValueError(f"{name} has {len(getattr(self, name))} rows, view_poses {v} (or none)")


class SceneStore(abc.ABC):
    """Versioned scenes by id. Methods block (Redis I/O); call them off the event loop."""

    @abc.abstractmethod
    def put(self, record: SceneRecord, if_absent: bool = False) -> tuple[int, bool]:
        """Store `record` as the scene's next version and make it current atomically.

        Sets record.version; returns (version, replaced) where replaced tells whether an older
        version was current. Raises VersionConflict when a newer version committed first, or
        with if_absent when the scene exists (several workers registering the sample at once).
        """

    @abc.abstractmethod
    def head(self, scene_id: str) -> dict[str, Any] | None:
        """SceneInfo of the current version (one cheap read), None when absent."""

    @abc.abstractmethod
    def get(self, scene_id: str, version: int | None = None, skip: tuple[str, ...] = ()) -> SceneRecord | None:
        """The whole record of `version` (default: the current one). When that version was
        replaced meanwhile, the current one is returned instead; None when the scene is gone.
        skip: per-vertex arrays of free width (the embeddings) the caller does not need; a store
        may return them empty ((N, 0)) instead of reading them, for records with a view index
        (one without is localised by the network, which needs them)."""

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
        """Release connections."""
