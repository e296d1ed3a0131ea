"""What one worker process holds while it serves: settings, the store, the loaded models, the
scene cache, the thread pools and bounded queues; and the two operations the routes call.

The routes only parse uploads and shape answers; registration and localisation run here, in
thread pools off the event loop, each behind a bounded queue that answers 429 when full.
"""
from __future__ import annotations

import asyncio
import contextvars
import functools
import json
import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable, TypeVar

import numpy as np

from service.api.admission import Admission
from service.api.errors import NotReady, Saturated, SceneNotFound, UnknownModel
from service.api.metrics import Metrics
from service.pipeline.decode import decode_frame
from service.pipeline.encoders import DEFAULT_MODEL, ModelBundle, available_models
from service.pipeline.localize import LocalizeConfig, localize, reads_embeddings
from service.pipeline.retrieve import RetrieveConfig
from service.scene.load import load_scene_mesh
from service.scene.registration import PreparedScene, prepare_scene
from service.scene.views import ViewIndexConfig
from service.settings import Settings
from service.store.base import SceneStore, StoreUnavailable, VersionConflict
from service.store.cache import SceneCache

log = logging.getLogger("reloc.runtime")
T = TypeVar("T")


def load_bundles(models_dir: Path, threads: int) -> dict[str, ModelBundle]:
    """Every installed model under models_dir, by directory name; broken ones are logged and skipped."""
    bundles: dict[str, ModelBundle] = {}
    for name, path in available_models(str(models_dir)).items():
        try:
            bundles[name] = ModelBundle.load(path, threads=threads)
        except Exception as exc:  # a broken model must not keep the others from serving
            log.error("model not loaded", extra={"model": name, "error": f"{type(exc).__name__}: {exc}"})
    return bundles


def lower_priority(nice: int) -> None:
    """Add `nice` to the calling thread's niceness (Linux schedules threads one by one; threads
    it starts inherit it). Registration runs in such a thread: under load, a re-registration
    then delays localisations less. Where the OS refuses, the thread keeps its priority."""
    if nice <= 0 or not hasattr(os, "setpriority"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except OSError as exc:
        log.warning("registration priority unchanged", extra={"error": str(exc)})


def registers_embeddings(settings: Settings) -> bool:
    """Whether registrations under `settings` run the mesh encoder and store its output."""
    return settings.embeddings == "always" or reads_embeddings(settings.localize_method) or not settings.view_positions


class Runtime:
    def __init__(self, settings: Settings, store: SceneStore, bundles: dict[str, ModelBundle],
                 metrics: Metrics | None = None) -> None:
        self.settings, self.store, self.bundles = settings, store, bundles
        self.metrics = metrics or Metrics()
        keep = reads_embeddings(settings.localize_method)
        self.cache: SceneCache[PreparedScene] = SceneCache(
            store, functools.partial(PreparedScene.from_record, keep_embeddings=keep), settings.cache_scenes,
            skip=() if keep else ("embeddings",))
        self.localize_pool = ThreadPoolExecutor(settings.localize_threads, thread_name_prefix="localize")
        # each localisation decodes its colour image here while its own thread decodes the depth
        self.decode_pool = ThreadPoolExecutor(settings.localize_threads, thread_name_prefix="decode")
        self.register_pool = ThreadPoolExecutor(1, thread_name_prefix="register", initializer=lower_priority,
                                                initargs=(settings.register_nice,))
        self.localize_queue = Admission(settings.queue_size, "localisations", settings.retry_after_s)
        self.register_queue = Admission(2, "registrations", settings.retry_after_s)
        retrieve = RetrieveConfig(movable_icp=settings.movable_surfaces, movable_weight=settings.movable_weight)
        self.localize_config = LocalizeConfig(confidence_threshold=settings.confidence_threshold,
                                              min_valid_depth=settings.min_valid_depth_fraction,
                                              ambiguity_margin=settings.ambiguity_margin,
                                              method=settings.localize_method, retrieve=retrieve)
        self.view_config = ViewIndexConfig(positions=settings.view_positions) if settings.view_positions else None
        self.metrics.gauge("reloc_localize_queue_depth", "localisations pending or running in this worker",
                           lambda: self.localize_queue.inside)
        self.metrics.gauge("reloc_scene_cache_entries", "prepared scenes cached by this worker", lambda: len(self.cache))
        self.metrics.gauge("reloc_scene_cache_hits_total", "scene cache hits", lambda: self.cache.hits)
        self.metrics.gauge("reloc_scene_cache_misses_total", "scene cache misses", lambda: self.cache.misses)

    # ------------------------------------------------------------------ models
    @property
    def default_model(self) -> str:
        if self.settings.default_model:
            return self.settings.default_model
        if DEFAULT_MODEL in self.bundles or not self.bundles:
            return DEFAULT_MODEL
        return sorted(self.bundles)[0]

    def bundle(self, name: str | None) -> ModelBundle:
        if not self.bundles:
            raise NotReady(f"no model is installed under {self.settings.models_dir}")
        name = name or self.default_model
        if name not in self.bundles:
            raise UnknownModel(f"model {name!r} is not installed; installed: {', '.join(sorted(self.bundles))}")
        return self.bundles[name]

    def readiness_problem(self) -> str | None:
        if not self.bundles:
            return f"no model loaded (none installed under {self.settings.models_dir})"
        if self.default_model not in self.bundles:
            return f"default model {self.default_model!r} is not installed"
        try:
            self.store.ping()
        except StoreUnavailable as exc:
            return str(exc)
        return None

    # ------------------------------------------------------------------ threads
    async def _run(self, pool: ThreadPoolExecutor, queue: Admission, fn: Callable[..., T], *args: Any) -> T:
        """Run fn in the pool behind the bounded queue (Saturated at once when it is full).

        The place is given back when the work itself ends, not when the request does: a
        client that hangs up must not let more work pile up in the pool than the queue admits.
        The work runs in this request's context, so its logs carry the request id.
        """
        queue.acquire()
        try:
            future = pool.submit(contextvars.copy_context().run, fn, *args)
        except BaseException:
            queue.release()
            raise
        future.add_done_callback(queue.release)
        return await asyncio.wrap_future(future)

    # ------------------------------------------------------------------ registration
    async def register(self, scene_id: str, mesh: bytes, mesh_name: str | None, semantic: bytes | None,
                       semantic_name: str | None, dynamic_classes: str | None, model: str | None,
                       up: str | None) -> tuple[dict, bool]:
        try:
            out = await self._run(self.register_pool, self.register_queue, self.register_sync, scene_id, mesh,
                                  mesh_name, semantic, semantic_name, dynamic_classes, model, up)
        except Exception as exc:
            self.metrics.registrations.inc(type(exc).__name__)
            raise
        self.metrics.registrations.inc("replaced" if out[1] else "created")
        return out

    def register_sync(self, scene_id: str, mesh: bytes, mesh_name: str | None, semantic: bytes | None,
                      semantic_name: str | None, dynamic_classes: str | None, model: str | None,
                      up: str | None, if_absent: bool = False) -> tuple[dict, bool]:
        """Validate, embed and store; nothing is written unless every step succeeded."""
        t0 = time.perf_counter()
        bundle = self.bundle(model)
        scene_mesh = load_scene_mesh(mesh, mesh_name, semantic, semantic_name, dynamic_classes, up,
                                     self.settings.max_vertices)
        t_load = time.perf_counter()
        steps: dict[str, float] = {}
        record = prepare_scene(scene_mesh.vertices, scene_mesh.faces, scene_mesh.colors,
                               scene_mesh.semantic_colors, scene_mesh.movable, scene_mesh.up, bundle,
                               scene_id=scene_id, model_name=model or self.default_model, timing_ms=steps,
                               views=self.view_config, embed=registers_embeddings(self.settings))
        version, replaced = self.store.put(record, if_absent=if_absent)
        t_stored = time.perf_counter()
        # This worker's first localisation in the new version should not pay for its ICP target,
        # grid and view arrays (about a second): build them now, while registration is waiting anyway.
        self._warm(scene_id)
        log.info("scene registered", extra={
            "scene_id": scene_id, "version": version, "replaced": replaced, "vertices": len(record.vertices),
            "load_ms": round((t_load - t0) * 1000, 1), "steps_ms": steps,
            "warm_ms": round((time.perf_counter() - t_stored) * 1000, 1),
            "total_ms": round((time.perf_counter() - t0) * 1000, 1)})
        return record.info(), replaced

    def _warm(self, scene_id: str) -> None:
        try:
            self.cache.get(scene_id)
        except StoreUnavailable as exc:  # registration succeeded; the first localisation builds it then
            log.warning("scene not warmed", extra={"scene_id": scene_id, "error": str(exc)})

    def register_directory(self, scene_id: str, directory: Path) -> tuple[dict, bool]:
        """Register a scene folder laid out like scenes/sample (mesh.ply, semantic.ply, scene.json)."""
        meta = json.loads((directory / "scene.json").read_text()) if (directory / "scene.json").exists() else {}
        semantic = directory / "semantic.ply"
        return self.register_sync(
            scene_id, (directory / "mesh.ply").read_bytes(), "mesh.ply",
            semantic.read_bytes() if semantic.exists() else None, "semantic.ply",
            json.dumps(meta.get("dynamic_classes", [])), None, json.dumps(meta.get("up", [0, 0, 1])),
            if_absent=True)

    def delete(self, scene_id: str) -> bool:
        removed = self.store.delete(scene_id)
        self.cache.forget(scene_id)
        return removed

    # ------------------------------------------------------------------ localisation
    async def localize(self, scene_id: str, rgb: bytes, depth: bytes, fx: float, fy: float, cx: float,
                       cy: float, depth_scale: float) -> dict:
        try:
            return await self._run(self.localize_pool, self.localize_queue, self.localize_sync, scene_id, rgb,
                                   depth, fx, fy, cx, cy, depth_scale, time.perf_counter())
        except Saturated:
            self.metrics.rejected.inc()
            raise

    def localize_sync(self, scene_id: str, rgb: bytes, depth: bytes, fx: float, fy: float, cx: float,
                      cy: float, depth_scale: float, t_queued: float | None = None) -> dict:
        t0 = time.perf_counter()
        timing: dict[str, float] = {}
        if t_queued is not None:
            timing["queue"] = round((t0 - t_queued) * 1000.0, 3)
        found = self.cache.get(scene_id)
        if found is None:
            raise SceneNotFound(scene_id)
        scene, version, stale = found
        bundle = self.bundles.get(scene.record.model)
        if bundle is None:
            raise NotReady(f"model {scene.record.model!r} of scene {scene_id!r} is not installed in this worker")
        t1 = time.perf_counter()
        timing["scene"] = round((t1 - t0) * 1000.0, 3)
        frame = decode_frame(rgb, depth, fx, fy, cx, cy, depth_scale, self.settings.max_depth_m,
                             self.settings.max_image_pixels, self.decode_pool)
        timing["decode"] = round((time.perf_counter() - t1) * 1000.0, 3)
        outcome = localize(bundle, scene, frame.color, frame.depth, frame.intrinsics, self.localize_config)
        timing.update(outcome.timing_ms)
        timing["total"] = round((time.perf_counter() - (t_queued or t0)) * 1000.0, 3)
        for stage, ms in outcome.timing_ms.items():
            self.metrics.stages.observe(ms / 1000.0, stage)
        self.metrics.outcomes.inc(outcome.status, outcome.reason or "")
        pose = outcome.world_from_camera
        ok = pose is not None and bool(np.all(np.isfinite(pose)))
        return {
            "scene_id": scene_id, "scene_version": version,
            "pose": np.asarray(pose, dtype=np.float64).tolist() if ok else None,
            "nan": not ok, "status": outcome.status if ok else "failed",
            "reason": outcome.reason if ok else (outcome.reason or "no_hypothesis"),
            "confidence": float(outcome.confidence) if ok else 0.0, "inliers": int(outcome.inliers),
            "correspondences": int(outcome.correspondences),
            "timing_ms": timing, "scene_vertices": int(len(scene.record.vertices)), "model": scene.record.model,
            "served_from_cache": stale,
        }

    # ------------------------------------------------------------------ lifecycle
    def autoload_sample(self) -> None:
        s = self.settings
        directory = Path(s.sample_scene_dir)
        if not s.sample_scene or not (directory / "mesh.ply").exists():
            return
        try:
            if self.store.head(s.sample_scene_id) is not None:
                return
            info, _ = self.register_directory(s.sample_scene_id, directory)
            log.info("sample scene registered", extra={"scene_id": s.sample_scene_id, "version": info["version"]})
        except VersionConflict:
            log.info("sample scene registered meanwhile by another worker", extra={"scene_id": s.sample_scene_id})
        except Exception as exc:  # the service still serves other scenes; readyz tells about models
            log.error("sample scene not registered", extra={"error": f"{type(exc).__name__}: {exc}"})

    def close(self) -> None:
        # Let running localisations finish (graceful shutdown), then release the store.
        self.localize_pool.shutdown(wait=True, cancel_futures=True)
        self.decode_pool.shutdown(wait=True)
        self.register_pool.shutdown(wait=True, cancel_futures=True)
        self.store.close()
