"""What one worker process holds while it serves: settings, the store, the loaded models, the
scene cache, the job queue, the thread pools and bounded queues; and the operations the routes
call.

The routes only parse uploads and shape answers. Localisation runs here, in a thread pool off
the event loop behind a bounded queue that answers 429 when full; registration and per-scene
learning are jobs (`service.jobs`): submitted here, run by `reloc worker` processes, or by a
low-priority thread of this process in the embedded setup.
"""
from __future__ import annotations

import asyncio
import contextvars
import functools
import io
import json
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from PIL import Image

import methods as registry
from core.geometry import Intrinsics
from core.gravity import Gravity
from core.render import MeshRenderer
from methods.base import Frame, LoadedScene, Method, MethodUnavailable, Prior, Resources
from scenes.plyio import binary_ply
from service.admission import Admission
from service.decode import decode_frame
from service.errors import JobFailed, MethodNotAvailable, NotReady, Saturated, SceneNotFound
from service.jobs import JobFinished, JobNotFound, Registrar, Tracker, Upload, accepted, open_jobs, submit_learning
from service.jobs.work import default_model
from service.metrics import Metrics
from service.scene.frames import read_scan
from service.scene.load import MeshError, check_upload
from service.scene.registration import load_record
from service.settings import REPO_ROOT, Settings
from service.store.base import SceneStore, StoreUnavailable, VersionConflict
from service.store.cache import SceneCache

log = logging.getLogger("reloc.runtime")
T = TypeVar("T")


RETRY_AFTER_S = 1
SAMPLE_SCENE_DIR = REPO_ROOT / "scenes" / "sample"
SAMPLE_SCENE_ID = "sample"


def directory_upload(scene_id: str, directory: Path) -> Upload:
    """The registration of a scene folder laid out like scenes/sample (mesh.ply, semantic.ply,
    scene.json), registered only where the scene does not exist."""
    meta = json.loads((directory / "scene.json").read_text()) if (directory / "scene.json").exists() else {}
    semantic = directory / "semantic.ply"
    return Upload(scene_id, (directory / "mesh.ply").read_bytes(), "mesh.ply",
                  semantic.read_bytes() if semantic.exists() else None, "semantic.ply",
                  json.dumps(meta.get("dynamic_classes", [])), None, json.dumps(meta.get("up", [0, 0, 1])),
                  if_absent=True)


class Runtime:
    """overrides: method name -> nested dict merged over its preset (tests and tools; an
    operator chooses presets with RELOC_PRESET)."""

    def __init__(self, settings: Settings, store: SceneStore, bundles: dict[str, Any],
                 metrics: Metrics | None = None, overrides: dict[str, dict[str, Any]] | None = None) -> None:
        self.settings, self.store, self.bundles = settings, store, bundles
        self.metrics = metrics or Metrics()
        self.resources = Resources(bundles, default_model(bundles), models_dir=str(settings.models_dir))
        presets = settings.presets
        self.methods: dict[str, Method[Any, Any]] = {
            name: registry.build(name, presets, self.resources, (overrides or {}).get(name))
            for name in settings.method_names}
        self.registrar = Registrar(settings, store, self.methods, bundles)
        self.cache: SceneCache[LoadedScene] = SceneCache(
            store, functools.partial(load_record, methods=list(self.methods.values())), settings.cache_scenes,
            methods=tuple(self.methods))
        self.localize_pool = ThreadPoolExecutor(settings.localize_threads, thread_name_prefix="localize")
        # each localisation decodes its colour image here while its own thread decodes the depth
        self.decode_pool = ThreadPoolExecutor(settings.localize_threads, thread_name_prefix="decode")
        self.localize_queue = Admission(settings.queue_size, "localisations", RETRY_AFTER_S)
        self.jobs = open_jobs(settings, store, self.registrar, on_done=self._after_job)
        self.metrics.sources.append(self.jobs.metrics_lines)
        self.metrics.gauge("reloc_localize_queue_depth", "localisations pending or running in this worker",
                           lambda: self.localize_queue.inside)
        self.metrics.gauge("reloc_scene_cache_entries", "prepared scenes cached by this worker",
                           lambda: len(self.cache))
        self.metrics.gauge("reloc_scene_cache_hits_total", "scene cache hits", lambda: self.cache.hits)
        self.metrics.gauge("reloc_scene_cache_misses_total", "scene cache misses", lambda: self.cache.misses)

    # ------------------------------------------------------------------ models
    @property
    def default_model(self) -> str:
        return self.registrar.default_model

    @property
    def needs_models(self) -> bool:
        return self.registrar.needs_models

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

    # ------------------------------------------------------------------ registration and jobs
    async def register(self, upload: Upload, wait: bool) -> tuple[int, dict[str, Any]]:
        """Submit the registration job; (HTTP status, body): 202 and the job at once, or with
        wait, 201 / 200 and the SceneInfo once the scene can be localised (202 and the job when
        that takes longer than register_wait_s). A failed job raises JobFailed."""
        loop = asyncio.get_running_loop()
        job = await loop.run_in_executor(None, self._submit, upload)
        if wait:
            job = await self.jobs.wait(job["job_id"], self.settings.register_wait_s)
        status = job["status"]
        if status == "failed":
            failure = await loop.run_in_executor(None, self.jobs.failure, job["job_id"])
            self.metrics.registrations.inc("failed")
            raise JobFailed(failure.error if failure else "registration failed",
                            failure.status_code if failure else 500)
        if status == "cancelled":
            self.metrics.registrations.inc("cancelled")
            raise JobFailed(f"registration job {job['job_id']} was cancelled", 409)
        if status != "done":
            return 202, accepted(job)
        info = dict(job["result"])
        replaced = bool(info.pop("replaced", False))
        self.metrics.registrations.inc("replaced" if replaced else "created")
        # this worker's first localisation in the new version should not pay for loading it
        await loop.run_in_executor(None, self._warm, upload.scene_id)
        return (200 if replaced else 201), info

    def _submit(self, upload: Upload) -> dict[str, Any]:
        """Queue the registration (off the event loop: the checks read the upload, pickling
        copies it); what is wrong with it at a glance is a 422 now, not a failed job later."""
        self.registrar.model_name(upload.model)
        if upload.mesh is None and upload.frames is None:
            raise MeshError("a registration needs 'mesh', 'frames' or both")
        if upload.mesh is not None:
            check_upload(upload.mesh, upload.mesh_name, upload.semantic, upload.semantic_name,
                         upload.dynamic_classes, upload.up, self.settings.max_vertices)
        if upload.frames is not None:
            read_scan(upload.frames, decode=False)   # the layout, the names, the sizes and the poses
        return self.jobs.submit("register", upload.scene_id, {}, upload.dumps())

    def _after_job(self, job: dict[str, Any]) -> None:
        """In the embedded setup: load the methods a learn job added while nobody waits."""
        if job["status"] == "done" and job["kind"] == "learn":
            self._warm(job["scene_id"])

    def _warm(self, scene_id: str) -> None:
        try:
            self.cache.get(scene_id)
        except (StoreUnavailable, MethodUnavailable) as exc:  # the first localisation builds it then
            log.warning("scene not warmed", extra={"scene_id": scene_id, "error": str(exc)})

    def scene_info(self, info: dict[str, Any]) -> dict[str, Any]:
        """SceneInfo with `learning`: the learn job of this version, while its record lasts."""
        job_id = self.jobs.learning(info["scene_id"])
        if job_id is None:
            return info
        try:
            job = self.jobs.get(job_id)
        except JobNotFound:
            return info
        return {**info, "learning": job} if job.get("version") == info["version"] else info

    def job(self, job_id: str) -> dict[str, Any]:
        job = self.jobs.get(job_id)
        if job["status"] == "done" and isinstance(job.get("result"), dict):
            job["result"] = {k: v for k, v in job["result"].items() if k != "replaced"}
        return job

    def cancel_job(self, job_id: str) -> dict[str, Any]:
        return self.jobs.cancel(job_id)

    def register_directory(self, scene_id: str, directory: Path) -> tuple[dict, bool]:
        """Register a scene folder laid out like scenes/sample (mesh.ply, semantic.ply,
        scene.json) in this process, and queue its learning."""
        info, replaced = self.registrar.register(directory_upload(scene_id, directory), Tracker(lambda _p, _e: None))
        if self.registrar.learned:
            info = {**info, "learning": submit_learning(self.jobs, scene_id, int(info["version"]))}
        self._warm(scene_id)
        return info, replaced

    def delete(self, scene_id: str) -> bool:
        removed = self.store.delete(scene_id)
        self.cache.forget(scene_id)
        learning = self.jobs.learning(scene_id) if removed else None
        if learning is not None:  # nothing is left for it to add to
            try:
                self.jobs.cancel(learning)
            except (JobFinished, JobNotFound):
                pass
        return removed

    # ------------------------------------------------------------------ localisation
    async def localize(self, scene_id: str, rgb: bytes, depth: bytes | None, fx: float, fy: float, cx: float,
                       cy: float, depth_scale: float, method: str | None = None,
                       prior: Prior | None = None, gravity: np.ndarray | None = None) -> dict[str, Any]:
        return await self._on_localize_pool(self.localize_sync, scene_id, rgb, depth, fx, fy, cx, cy, depth_scale,
                                            method, time.perf_counter(), prior, gravity)

    async def _on_localize_pool(self, fn: Callable[..., T], *args: Any) -> T:
        """fn on the localisation pool behind its bounded queue; a rejection is counted."""
        try:
            return await self._run(self.localize_pool, self.localize_queue, fn, *args)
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

    def loaded(self, scene_id: str) -> tuple[LoadedScene, int, bool]:
        """(the scene as this worker holds it, its version, served from the cache while the
        store is unreachable); SceneNotFound when it is not registered."""
        found = self.cache.get(scene_id)
        if found is None:
            raise SceneNotFound(scene_id)
        return found

    def localize_sync(self, scene_id: str, rgb: bytes, depth: bytes | None, fx: float, fy: float, cx: float,
                      cy: float, depth_scale: float, method: str | None = None,
                      t_queued: float | None = None, prior: Prior | None = None,
                      gravity: np.ndarray | None = None) -> dict[str, Any]:
        t0 = time.perf_counter()
        timing: dict[str, float] = {}
        if t_queued is not None:
            timing["queue"] = round((t0 - t_queued) * 1000.0, 3)
        scene, version, stale = self.loaded(scene_id)
        chosen = self.method_for(scene, method)
        if depth is None and not chosen.answers_without_depth:
            # a frame without depth is localised from colour alone, by a method that can
            chosen = next((self.methods[n] for n in self.answers_with(scene)
                           if self.methods[n].answers_without_depth), chosen)
        t1 = time.perf_counter()
        timing["scene"] = round((t1 - t0) * 1000.0, 3)
        decoded = decode_frame(rgb, depth, fx, fy, cx, cy, depth_scale, self.settings.max_depth_m,
                               self.settings.max_image_pixels, self.decode_pool)
        timing["decode"] = round((time.perf_counter() - t1) * 1000.0, 3)
        outcome = chosen.localize(Frame(decoded.color, decoded.depth, decoded.intrinsics, prior,
                                        Gravity.of(gravity, scene.mesh.up)), scene)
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
            "served_from_cache": stale, "from_prior": outcome.from_prior,
        }

    # ------------------------------------------------------------------ rendering
    async def render(self, scene_id: str, world_from_camera: np.ndarray, intr: Intrinsics) -> bytes:
        """PNG of the scene's mesh, in its vertex colours, seen from world_from_camera with intr;
        on the localisation pool, behind its queue."""
        return await self._on_localize_pool(self.render_sync, scene_id, world_from_camera, intr)

    def render_sync(self, scene_id: str, world_from_camera: np.ndarray, intr: Intrinsics) -> bytes:
        scene = self.loaded(scene_id)[0]
        mesh = scene.mesh
        renderer = scene.shared("renderer", lambda: MeshRenderer(mesh.vertices, mesh.faces, mesh.colors))
        image = renderer.render(world_from_camera, intr).color
        buf = io.BytesIO()
        Image.fromarray(image).save(buf, format="PNG", compress_level=1)
        return buf.getvalue()

    def mesh_ply(self, scene_id: str) -> bytes:
        """The scene's mesh (vertices, colours, faces) as binary PLY, built once per loaded scene."""
        scene = self.loaded(scene_id)[0]
        mesh = scene.mesh
        return scene.shared("mesh.ply", lambda: binary_ply(mesh.vertices, mesh.faces, mesh.colors))

    # ------------------------------------------------------------------ lifecycle
    def autoload_sample(self) -> None:
        directory, scene_id = SAMPLE_SCENE_DIR, SAMPLE_SCENE_ID
        if not self.settings.sample_scene or not (directory / "mesh.ply").exists():
            return
        try:
            if self.store.head(scene_id) is not None:
                return
            if self.settings.job_backend == "queue":
                # one replica of those starting together queues it; a worker registers it
                if self.store.claim("autoload:sample", "queued", 600) == "queued":
                    job = self.jobs.submit("register", scene_id, {}, directory_upload(scene_id, directory).dumps())
                    log.info("sample scene queued", extra={"scene_id": scene_id, "job_id": job["job_id"]})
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
        self.jobs.close()
        self.store.close()
