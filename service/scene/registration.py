"""Registration: a validated SceneMesh -> the SceneRecord the store keeps, and per worker the
PreparedScene that localisation uses (record + ICP target, built once per scene version).

Steps: vertex normals, normalisation into [-1, 1], neighbour lists, the 12 vertex features,
the mesh encoder (ONNX, float16 output), the static mask from the movable classes, the
view index (a few thousand small renders, `service.scene.views`) with its coarse thumbnails,
and the nearest-point tables of the two ICP targets (the static vertices and points inside
large static faces, `service.pipeline.icp.target_arrays`; and the same of the whole mesh,
movable objects too), stored packed: workers do not compute them again.
"""
from __future__ import annotations

import dataclasses
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime, timezone

import numpy as np

from scenes.dataset import SceneMesh
from service.pipeline.encoders import ModelBundle
from service.pipeline.icp import IcpTarget, NearestGrid, target_arrays
from service.pipeline.retrieve import PreparedViews, coarse_thumbnails
from service.pipeline.routing import split_levels
from service.pipeline.timing import StageClock
from service.scene.features import neighbour_lists, normalisation, vertex_features, vertex_normals
from service.scene.views import ViewIndex, ViewIndexConfig, build_view_index, concatenate, keyframe_index
from service.store.base import SceneRecord

GRID_VOXEL = 0.03  # metres; the nearest-vertex table of the ICP target (service.pipeline.icp.NearestGrid)
# extra["view_coarse"] of a record whose coarse thumbnails this code made; workers pool them
# again for any other value (a record stored before, or by other pooling code)
COARSE_FORMAT = 1
_NO_GRID = np.zeros(0, np.uint8)  # no packed table stored


def prepare_scene(mesh_vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray,
                  semantic_colors: np.ndarray | None, movable: np.ndarray | None, up: np.ndarray,
                  bundle: ModelBundle, scene_id: str = "scene", model_name: str | None = None,
                  timing_ms: dict[str, float] | None = None,
                  views: ViewIndexConfig | None = ViewIndexConfig(),
                  keyframes: list | None = None, embed: bool = True) -> SceneRecord:
    """Everything the store keeps of one scene version.

    mesh_vertices: (N, 3) float32 metres, world frame; faces: (M, 3) int32; colors: (N, 3) uint8;
    semantic_colors: (N, 3) uint8 or None (unknown class, zero features); movable: (N,) bool or
    None (all static); up: (3,) world up. timing_ms, when given, receives the time per step.
    views: how to render the view index; None registers the scene without one (then only the
    network's correspondences can localise in it). keyframes: real frames of the scene with
    known poses, [(colour, depth, intrinsics, world_from_camera)], added to the view index
    (the per-scene refinement of the 'views' method). embed=False skips the mesh encoder and
    stores an (N, 0) embedding matrix: only the 'paper' and 'hybrid' methods read it, and a
    scene without it is localised with 'views' (so it needs a view index).
    """
    if not embed and views is None:
        raise ValueError("a scene without a view index needs its vertex embeddings (embed=True)")
    lap = StageClock(timing_ms).lap
    vertices = np.ascontiguousarray(mesh_vertices, dtype=np.float32)
    faces = np.ascontiguousarray(faces, dtype=np.int32)
    n = len(vertices)
    normals = vertex_normals(vertices, faces)
    center, scale = normalisation(vertices)
    lap("normals")
    neighbours = neighbour_lists(faces, n, bundle.neighbours)
    lap("neighbours")
    features = vertex_features(vertices, normals, colors, semantic_colors, center, scale)
    if embed:
        embeddings = np.ascontiguousarray(bundle.embed_mesh(features, neighbours), dtype=np.float16)
        lap("mesh_encoder")
    else:
        embeddings = np.zeros((n, 0), np.float16)
    static = np.ones(n, dtype=bool) if movable is None else ~np.asarray(movable, dtype=bool)
    index = build_view_index(vertices, faces, colors, up, views) if views is not None else ViewIndex.empty()
    if keyframes:
        index = concatenate(index, keyframe_index(keyframes))
    coarse_depth, coarse_color = coarse_thumbnails(index)
    lap("views")
    # the distance transform behind the ICP grid is most of what a worker spends on a scene it
    # has not cached (0.56 s of 1 s at 60k vertices): done once here, stored packed (1.5 MB)
    grid_blob, grid_meta = _packed_grid(vertices, faces, normals, static)
    all_blob, all_meta = _packed_grid(vertices, faces, normals, None) if not static.all() else (_NO_GRID, None)
    lap("icp_grid")
    extra = {"model_version": str(bundle.meta.get("version", "")), "neighbours": int(bundle.neighbours)}
    if grid_meta is not None:
        extra["icp_grid"] = grid_meta
    if all_meta is not None:
        extra["icp_grid_all"] = all_meta
    if len(index):
        extra["view_coarse"] = COARSE_FORMAT
    record = SceneRecord(
        scene_id=scene_id, model=model_name or bundle.name, vertices=vertices, faces=faces,
        normals=normals.astype(np.float32), colors=np.ascontiguousarray(colors, dtype=np.uint8),
        static=static, embeddings=embeddings, center=np.asarray(center, np.float64), scale=float(scale),
        up=np.asarray(up, np.float64),
        registered_at=datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
        extra=extra, icp_grid=grid_blob, icp_grid_all=all_blob,
        view_coarse_depth=coarse_depth, view_coarse_color=coarse_color,
        **index.arrays(),
    )
    record.check()
    return record


def _packed_grid(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                 static: np.ndarray | None) -> tuple[np.ndarray, dict | None]:
    """The packed nearest-point table of the ICP target over `static` (None = every vertex)."""
    points, _, _ = target_arrays(vertices, faces, normals, None, static)
    grid = NearestGrid.for_points(points, GRID_VOXEL)
    return grid.pack() if grid is not None else (_NO_GRID, None)


def _target(record: SceneRecord, static: np.ndarray | None, blob: np.ndarray, meta: dict | None) -> IcpTarget:
    """The ICP target over `static` (None = every vertex), with the stored table when it is the
    one this code would build (`NearestGrid.unpack` checks), else a new one."""
    points, normals, colors = target_arrays(record.vertices, record.faces, record.normals, record.colors, static)
    grid, voxel = None, NearestGrid.voxel_for(points, GRID_VOXEL)
    if blob.size and voxel:
        grid = NearestGrid.unpack(blob, meta, points, voxel)
    return IcpTarget.from_arrays(points, normals, grid_voxel=GRID_VOXEL, colors=colors, grid=grid)


@dataclass
class PreparedScene:
    """One scene version ready for localisation in this worker.

    record: the stored arrays (shared, read-only); icp_target: static vertices and the samples
    inside large static faces, with normals, luminance, k-d tree and nearest-point grid
    (`service.pipeline.icp.target_arrays`); static_count: number of static
    vertices; views: the view index ready for comparison (None when the scene was registered
    without one); full_target: the same over every vertex, movable objects too (None when no
    vertex is movable: icp_target is then the whole mesh).
    """

    record: SceneRecord
    icp_target: IcpTarget
    static_count: int
    views: PreparedViews | None = None
    built_ms: float = 0.0
    full_target: IcpTarget | None = None
    extra: dict = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)
    _levels: list[np.ndarray] | None = field(default=None, repr=False, compare=False)

    @property
    def scene_id(self) -> str:
        return self.record.scene_id

    def embedding_levels(self, level_dims: tuple[int, ...] | list[int]) -> list[np.ndarray]:
        """The vertex embeddings cut into one contiguous array per routing level
        (`service.pipeline.routing.split_levels`), made on first use and kept. The whole matrix
        is then dropped from this worker's copy of the record, so that the scene holds the
        embeddings once. A scene has one model, so its levels never change."""
        with self._lock:  # localisation threads of one worker share the scene
            if self._levels is None:
                self._levels = split_levels(self.record.embeddings, level_dims)
                self.record = dataclasses.replace(self.record, embeddings=self.record.embeddings[:, :0])
            if [e.shape[1] for e in self._levels] != list(level_dims):
                raise ValueError(f"scene {self.scene_id!r} was cut into levels "
                                 f"{[e.shape[1] for e in self._levels]}, not {list(level_dims)}")
            return self._levels

    @property
    def has_embeddings(self) -> bool:
        """Whether the scene was registered with its vertex embeddings (this worker may have
        dropped them from its copy, or cut them by level)."""
        return self._levels is not None or self.record.embeddings.shape[1] > 0

    @property
    def version(self) -> int:
        return self.record.version

    @classmethod
    def from_mesh(cls, mesh: SceneMesh, bundle: ModelBundle, scene_id: str = "scene") -> "PreparedScene":
        """Register a SceneMesh (scenes/dataset.py) in memory only, as `reloc eval` does."""
        record = prepare_scene(mesh.vertices, mesh.faces, mesh.colors, mesh.semantic_colors, mesh.movable,
                               mesh.up, bundle, scene_id=scene_id)
        record.version = 1
        return cls.from_record(record)

    @classmethod
    def from_record(cls, record: SceneRecord, keep_embeddings: bool = True) -> "PreparedScene":
        """keep_embeddings=False drops the vertex embeddings (768 float16 per vertex, most of a
        record) from this worker's copy: only the 'paper' and 'hybrid' methods read them, and a
        scene without a view index, which falls back to 'paper', keeps them."""
        t0 = time.perf_counter()
        if not keep_embeddings and record.embeddings.size and len(record.view_poses):
            record = dataclasses.replace(record, embeddings=np.zeros((len(record.vertices), 0), np.float16))
        static = np.asarray(record.static, dtype=bool)
        # the two targets on two threads: inflating the tables and most of numpy let go of the
        # GIL. With the whole mesh's k-d tree left to first use and ISA-L's inflate, preparing
        # the bench's 60k-vertex room (a scene-cache miss) took 0.13 s instead of 0.32 s
        with ThreadPoolExecutor(1, thread_name_prefix="scene-target") as pool:
            pending = None if static.all() else \
                pool.submit(_target, record, None, record.icp_grid_all, record.extra.get("icp_grid_all"))
            target = _target(record, static, record.icp_grid, record.extra.get("icp_grid"))
            target.tree   # every localisation's final fit reads it; the whole mesh's builds on first use
            full = None if pending is None else pending.result()
        views = None
        if len(record.view_poses):
            # from_index pools them again when they do not fit the index (none stored: 0 rows)
            stored = record.extra.get("view_coarse") == COARSE_FORMAT
            coarse = (record.view_coarse_depth, record.view_coarse_color) if stored else None
            views = PreparedViews.from_index(ViewIndex(record.view_poses, record.view_depth, record.view_color), coarse)
        return cls(record, target, int(static.sum()), views, (time.perf_counter() - t0) * 1000.0, full_target=full)
