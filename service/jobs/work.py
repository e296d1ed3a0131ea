"""The work of the jobs, the same wherever it runs: a registration (validate the upload, prepare
the methods that do not learn, store a new version) and a version's per-scene learning
(prepare the methods that learn, add their artifacts to that version).

Each write carries the job's claim (`service.store.base`): a cancelled job writes nothing, and
a job run again after a crash that came after its write does not write twice.
"""
from __future__ import annotations

import logging
import pickle
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

import methods as registry
from core.fusion import FusionConfig, fuse, up_from_poses
from core.mesh import SceneMesh
from core.timing import StageClock
from methods.base import DEFAULT_MODEL, Method, MethodUnavailable, Registration
from service.errors import NotReady, UnknownModel
from service.jobs.base import Cancelled, Failure, JobFinished, JobNotFound, JobQueue, Tracker
from service.scene.frames import ArchiveError, Scan, read_scan
from service.scene.load import MeshError, load_scene_mesh, parse_up
from service.scene.registration import prepare_artifacts, prepare_record
from service.settings import Settings
from service.store.base import COMMITTED, ClaimTaken, SceneStore, StoreUnavailable, VersionConflict

log = logging.getLogger("reloc.jobs")


@dataclass
class Upload:
    """What a registration job reads: the request's fields, as uploaded."""

    scene_id: str
    mesh: bytes | None
    mesh_name: str | None = None
    semantic: bytes | None = None
    semantic_name: str | None = None
    dynamic_classes: str | None = None
    model: str | None = None
    up: str | None = None
    if_absent: bool = False
    frames: bytes | None = None

    def dumps(self) -> bytes:
        return pickle.dumps(self, protocol=pickle.HIGHEST_PROTOCOL)

    @staticmethod
    def loads(blob: bytes) -> Upload:
        # the blob is written by this service's own API into its own store
        out = pickle.loads(blob)  # noqa: S301
        if not isinstance(out, Upload):
            raise TypeError("not an upload")
        return out


def default_model(bundles: dict[str, Any]) -> str:
    """The model a registration naming none uses: the default one, else the first installed."""
    if DEFAULT_MODEL in bundles or not bundles:
        return DEFAULT_MODEL
    return sorted(bundles)[0]


def claim_of(job_id: str) -> str:
    """The store claim a job's write carries."""
    return f"job:{job_id}"


class Registrar:
    """What registration and learning need, held once per process that runs jobs (a
    `reloc worker`, or the API process in the embedded setup): the settings, the store, the
    methods this deployment runs and the loaded models."""

    def __init__(self, settings: Settings, store: SceneStore, methods: dict[str, Method[Any, Any]],
                 bundles: dict[str, Any]) -> None:
        self.settings, self.store, self.methods, self.bundles = settings, store, methods, bundles
        self.learned = registry.learned(list(methods))

    # ------------------------------------------------------------------ models
    @property
    def default_model(self) -> str:
        return default_model(self.bundles)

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

    # ------------------------------------------------------------------ work
    def register(self, upload: Upload, progress: Tracker, claim: str | None = None) -> tuple[dict[str, Any], bool]:
        """Validate, prepare the methods that do not learn, store a new version; nothing is
        written unless every step succeeded. Returns (SceneInfo, replaced)."""
        t0 = time.perf_counter()
        model_name = self.model_name(upload.model)
        scene_mesh, scan = self._mesh(upload, progress)
        keyframes = scan.keyframes() if scan is not None and upload.mesh is not None else []
        scan_poses = None if scan is None else np.stack([f.world_from_camera for f in scan.frames])
        # a scan's reading and fusion take the first 30 % of the job, a mesh's parsing 5 %
        start = 0.3 if upload.frames is not None else 0.05
        progress(start)
        t_load = time.perf_counter()
        steps: dict[str, float] = {}
        now = [m for name, m in self.methods.items() if name not in self.learned]
        try:
            record = prepare_record(scene_mesh, now, upload.scene_id, model_name, keyframes, timing_ms=steps,
                                    progress=progress.part(start, 0.95), scan_poses=scan_poses)
        except MethodUnavailable as exc:
            raise NotReady(str(exc)) from exc
        version, replaced = self.store.put(record, if_absent=upload.if_absent, claim=claim)
        progress(1.0)
        log.info("scene registered", extra={
            "scene_id": upload.scene_id, "version": version, "replaced": replaced, "vertices": len(record.mesh),
            "load_ms": round((t_load - t0) * 1000, 1), "steps_ms": steps,
            "total_ms": round((time.perf_counter() - t0) * 1000, 1)})
        return record.info(), replaced

    def _mesh(self, upload: Upload, progress: Tracker) -> tuple[SceneMesh, Scan | None]:
        """The upload's mesh and its scan (None without frames); with a scan and no mesh, the
        mesh fused from the scan (its up from the cameras unless `up` is given). The scan's
        frames are keyframes only beside a mesh of its own: the frames that fused a mesh are
        the mesh's appearance already, while their poses tell every registration where cameras go."""
        scan = None
        if upload.frames is not None:
            scan = read_scan(upload.frames, progress=progress.part(0.0, 0.1))
        if upload.mesh is not None:
            mesh = load_scene_mesh(upload.mesh, upload.mesh_name, upload.semantic, upload.semantic_name,
                                   upload.dynamic_classes, upload.up, self.settings.max_vertices)
            return mesh, scan
        if scan is None:
            raise MeshError("a registration needs a mesh or frames")
        poses = np.stack([f.world_from_camera for f in scan.frames])
        vertices, faces, colors = fuse([(f.color, f.depth, f.world_from_camera) for f in scan.frames],
                                       scan.intrinsics, FusionConfig(), progress.part(0.1, 0.3))
        if len(faces) == 0:
            raise ArchiveError("the frames fused into no surface: check the poses and the depth scale")
        if len(vertices) > self.settings.max_vertices:
            raise ArchiveError(f"the fused mesh has {len(vertices)} vertices, more than the "
                               f"{self.settings.max_vertices} allowed")
        up = parse_up(upload.up) if upload.up else up_from_poses(poses)
        return SceneMesh(vertices, faces, colors, np.zeros_like(colors), np.zeros(len(vertices), bool), up), scan

    def learn(self, scene_id: str, version: int, progress: Tracker, claim: str | None = None) -> dict[str, Any]:
        """Prepare the methods that learn for `version` and add their artifacts to it; its
        new SceneInfo. VersionConflict when the version is no longer the current one."""
        t0 = time.perf_counter()
        record = self.store.get(scene_id, version, methods=())
        if record is None or record.version != version:
            raise VersionConflict(f"scene {scene_id!r} version {version} is no longer current")
        progress(0.02)
        steps: dict[str, float] = {}
        try:
            learning = [self.methods[name] for name in self.learned]
            artifacts = prepare_artifacts(Registration(record.mesh, record.model), learning, StageClock(steps),
                                          progress.part(0.02, 0.98))
        except MethodUnavailable as exc:
            raise NotReady(str(exc)) from exc
        info = self.store.add_artifacts(scene_id, version, artifacts, claim=claim)
        progress(1.0)
        log.info("scene learned", extra={"scene_id": scene_id, "version": version, "methods": sorted(artifacts),
                                         "steps_ms": steps, "total_ms": round((time.perf_counter() - t0) * 1000, 1)})
        return info


def client_failure(exc: BaseException) -> Failure | None:
    """The Failure of an error in what was submitted, or of a service that cannot do it now
    (the store down, no model): said as it is, not retried; None for any other error."""
    if isinstance(exc, (MeshError, UnknownModel)):
        return Failure(str(exc), 422)
    if isinstance(exc, VersionConflict):
        return Failure(str(exc), 409)
    if isinstance(exc, (NotReady, StoreUnavailable)):
        return Failure(str(exc), 503)
    return None


def perform(registrar: Registrar, jobs: JobQueue, kind: str, job_id: str, scene_id: str, params: dict[str, Any],
            blob: bytes | None, progress: Tracker) -> dict[str, Any]:
    """Run one job to its outcome: {'result': SceneInfo} or {'failure': {error, status_code}}
    for what a retry cannot mend. Cancelled and any other error propagate (the backend marks
    the job cancelled, or failed and retried)."""
    claim = claim_of(job_id)
    try:
        if kind == "register":
            if blob is None:
                raise VersionConflict("the registration's upload expired before a worker took it")
            try:
                info, replaced = registrar.register(Upload.loads(blob), progress, claim)
            except ClaimTaken as exc:
                if exc.value != COMMITTED:
                    raise
                # an earlier run of this job stored the version and then died
                info, replaced = registrar.store.head(scene_id) or {}, True
            if registrar.learned and info:
                info = {**info, "learning": submit_learning(jobs, scene_id, int(info["version"]))}
            return {"result": {**info, "replaced": replaced}}
        if kind == "learn":
            try:
                info = registrar.learn(scene_id, int(params["version"]), progress, claim)
            except ClaimTaken as exc:
                if exc.value != COMMITTED:
                    raise
                info = registrar.store.head(scene_id) or {}
            return {"result": info}
        raise ValueError(f"unknown job kind {kind!r}")
    except ClaimTaken as exc:
        raise Cancelled(str(exc)) from exc
    except Exception as exc:
        failure = client_failure(exc)
        if failure is None:
            raise
        log.warning("job failed", extra={"job_id": job_id, "kind": kind, "scene_id": scene_id,
                                         "error": failure.error})
        return {"failure": {"error": failure.error, "status_code": failure.status_code}}


def submit_learning(jobs: JobQueue, scene_id: str, version: int) -> dict[str, Any]:
    """Queue the learn job of a new version, cancelling the unfinished one of the version it
    replaced; the new job's record."""
    previous = jobs.learning(scene_id)
    if previous is not None:
        try:
            job = jobs.get(previous)
            if job.get("version") == version:
                return job
            jobs.cancel(previous)
        except (JobFinished, JobNotFound):
            pass
    return jobs.submit("learn", scene_id, {"version": version})
