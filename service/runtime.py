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
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

import methods as registry
from methods.base import DEFAULT_MODEL, Frame, LoadedScene, Method, MethodUnavailable, Resources
from service.admission import Admission
from service.decode import decode_frame
from service.errors import MethodNotAvailable, NotReady, Saturated, SceneNotFound, UnknownModel
from service.metrics import Metrics
from service.scene.load import load_scene_mesh
from service.scene.registration import load_record, prepare_record
from service.settings import REPO_ROOT, Settings
from service.store.base import SceneStore, StoreUnavailable, VersionConflict
from service.store.cache import SceneCache

log = logging.getLogger("reloc.runtime")
T = TypeVar("T")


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


# niceness added to the registration thread: a registration (seconds of CPU) yields the
# cores to localisations
REGISTER_NICE = 10
RETRY_AFTER_S = 1
SAMPLE_SCENE_DIR = REPO_ROOT / "scenes" / "sample"
SAMPLE_SCENE_ID = "sample"


class Runtime:
    """overrides: method name -> nested dict merged over its preset (tests and tools; an
    operator chooses presets with RELOC_PRESET)."""

    def __init__(self, settings: Settings, store: SceneStore, bundles: dict[str, Any],
                 metrics: Metrics | None = None, overrides: dict[str, dict[str, Any]] | None = None) -> None:
        self.settings, self.store, self.bundles = settings, store, bundles
        self.metrics = metrics or Metrics()
        self.resources = Resources(bundles, self.default_model)
        presets = settings.presets
        self.methods: dict[str, Method[Any, Any]] = {
            name: registry.build(name, presets, self.resources, (overrides or {}).get(name))
            for name in settings.method_names}
        self.cache: SceneCache[LoadedScene] = SceneCache(
            store, functools.partial(load_record, methods=list(self.methods.values())), settings.cache_scenes,
            methods=tuple(self.methods))
        self.localize_pool = ThreadPoolExecutor(settings.localize_threads, thread_name_prefix="localize")
        # each localisation decodes its colour image here while its own thread decodes the depth
        self.decode_pool = ThreadPoolExecutor(settings.localize_threads, thread_name_prefix="decode")
        self.register_pool = ThreadPoolExecutor(1, thread_name_prefix="register", initializer=lower_priority,
                                                initargs=(REGISTER_NICE,))
        self.localize_queue = Admission(settings.queue_size, "localisations", RETRY_AFTER_S)
        self.register_queue = Admission(2, "registrations", RETRY_AFTER_S)
        self.metrics.gauge("reloc_localize_queue_depth", "localisations pending or running in this worker",
                           lambda: self.localize_queue.inside)
        self.metrics.gauge("reloc_scene_cache_entries", "prepared scenes cached by this worker",
                           lambda: len(self.cache))
        self.metrics.gauge("reloc_scene_cache_hits_total", "scene cache hits", lambda: self.cache.hits)
        self.metrics.gauge("reloc_scene_cache_misses_total", "scene cache misses", lambda: self.cache.misses)

    # ------------------------------------------------------------------ models
    @property
    def default_model(self) -> str:
        if DEFAULT_MODEL in self.bundles or not self.bundles:
            return DEFAULT_MODEL
        return sorted(self.bundles)[0]

    @property
    def needs_models(self) -> bool:
        return any(m.needs_models for m in self.methods.values())

    def model_name(self, name: str | None) -> str:
        """The model a registration names (default: the default one); UnknownModel when a
        method this deployment runs reads models and it is not installed."""
        name = name or self.default_model
        if self.needs_models:
            if not self.bundles:
                raise NotReady(f"no model is installed under {self.settings.models_dir}")
            if name not in self.bundles:
                raise UnknownModel(f"model {name!r} is not installed; installed: {', '.join(sorted(self.bundles))}")
        return name

    def readiness_problem(self) -> str | None:
        if self.needs_models and not self.bundles:
            return f"no model loaded (none installed under {self.settings.models_dir})"
        if self.needs_models and self.default_model not in self.bundles:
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
        """Validate, prepare every method's artifacts and store; nothing is written unless
        every step succeeded."""
        t0 = time.perf_counter()
        model_name = self.model_name(model)
        scene_mesh = load_scene_mesh(mesh, mesh_name, semantic, semantic_name, dynamic_classes, up,
                                     self.settings.max_vertices)
        t_load = time.perf_counter()
        steps: dict[str, float] = {}
        try:
            record = prepare_record(scene_mesh, list(self.methods.values()), scene_id, model_name, timing_ms=steps)
        except MethodUnavailable as exc:
            raise NotReady(str(exc)) from exc
        version, replaced = self.store.put(record, if_absent=if_absent)
        t_stored = time.perf_counter()
        # This worker's first localisation in the new version should not pay for loading it:
        # load it now, while registration is waiting anyway.
        self._warm(scene_id)
        log.info("scene registered", extra={
            "scene_id": scene_id, "version": version, "replaced": replaced, "vertices": len(record.mesh),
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
                       cy: float, depth_scale: float, method: str | None = None) -> dict[str, Any]:
        try:
            return await self._run(self.localize_pool, self.localize_queue, self.localize_sync, scene_id, rgb,
                                   depth, fx, fy, cx, cy, depth_scale, method, time.perf_counter())
        except Saturated:
            self.metrics.rejected.inc()
            raise

    def method_for(self, scene: LoadedScene, name: str | None) -> Method[Any, Any]:
        """The method that answers: the one named, else the configured one; MethodNotAvailable
        when the scene or this deployment has no such method, NotReady when it cannot load here."""
        name = name or self.settings.method
        if name not in self.methods:
            raise MethodNotAvailable(f"method {name!r} is not run by this service; it runs: "
                                     f"{', '.join(self.methods)}")
        if name not in scene.artifacts:
            raise MethodNotAvailable(f"scene {scene.scene_id!r} has no {name!r} artifacts; it answers with: "
                                     f"{', '.join(self.answers_with(scene)) or 'nothing (register it again)'}")
        if name not in scene.states:
            raise NotReady(f"method {name!r} cannot run in this worker for scene {scene.scene_id!r} "
                           f"(model {scene.model!r} not installed)")
        return self.methods[name]

    def answers_with(self, scene: LoadedScene) -> list[str]:
        return [name for name in self.methods if name in scene.states]

    def localize_sync(self, scene_id: str, rgb: bytes, depth: bytes, fx: float, fy: float, cx: float,
                      cy: float, depth_scale: float, method: str | None = None,
                      t_queued: float | None = None) -> dict[str, Any]:
        t0 = time.perf_counter()
        timing: dict[str, float] = {}
        if t_queued is not None:
            timing["queue"] = round((t0 - t_queued) * 1000.0, 3)
        found = self.cache.get(scene_id)
        if found is None:
            raise SceneNotFound(scene_id)
        scene, version, stale = found
        chosen = self.method_for(scene, method)
        t1 = time.perf_counter()
        timing["scene"] = round((t1 - t0) * 1000.0, 3)
        decoded = decode_frame(rgb, depth, fx, fy, cx, cy, depth_scale, self.settings.max_depth_m,
                               self.settings.max_image_pixels, self.decode_pool)
        timing["decode"] = round((time.perf_counter() - t1) * 1000.0, 3)
        outcome = chosen.localize(Frame(decoded.color, decoded.depth, decoded.intrinsics), scene)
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
            "correspondences": int(outcome.correspondences), "method": outcome.method,
            "timing_ms": timing, "scene_vertices": len(scene.mesh), "model": scene.model,
            "served_from_cache": stale,
        }

    # ------------------------------------------------------------------ lifecycle
    def autoload_sample(self) -> None:
        directory, scene_id = SAMPLE_SCENE_DIR, SAMPLE_SCENE_ID
        if not self.settings.sample_scene or not (directory / "mesh.ply").exists():
            return
        try:
            if self.store.head(scene_id) is not None:
                return
            info, _ = self.register_directory(scene_id, directory)
            log.info("sample scene registered", extra={"scene_id": scene_id, "version": info["version"]})
        except VersionConflict:
            log.info("sample scene registered meanwhile by another worker", extra={"scene_id": scene_id})
        except Exception as exc:  # the service still serves other scenes; readyz tells about models
            log.error("sample scene not registered", extra={"error": f"{type(exc).__name__}: {exc}"})

    def close(self) -> None:
        # Let running localisations finish (graceful shutdown), then release the store.
        self.localize_pool.shutdown(wait=True, cancel_futures=True)
        self.decode_pool.shutdown(wait=True)
        self.register_pool.shutdown(wait=True, cancel_futures=True)
        self.store.close()
