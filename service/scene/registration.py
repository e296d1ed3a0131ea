"""Registration: a validated SceneMesh -> the SceneRecord the store keeps (the mesh and each
method's artifacts), and per worker the LoadedScene that localisation reads (each method's
state, built once per scene version)."""
from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

import numpy as np

from core.mesh import MeshArrays, SceneMesh
from core.timing import StageClock
from methods.base import Artifacts, LoadedScene, Method, MethodUnavailable, Registration
from service.store.base import SceneRecord

log = logging.getLogger("reloc.registration")


def prepare_record(mesh: SceneMesh, methods: list[Method[Any, Any]], scene_id: str = "scene", model: str = "",
                   keyframes: list[Any] | None = None, timing_ms: dict[str, float] | None = None,
                   progress: Callable[[float], None] | None = None,
                   scan_poses: np.ndarray | None = None) -> SceneRecord:
    """Everything the store keeps of one scene version: the mesh with its normals, static mask
    and semantic colours, and the artifacts of each of `methods` (in order: a composition after
    its parts). timing_ms, when given, receives the time per step; progress, the fraction of
    the whole done (each method an equal share); keyframes and scan_poses: see Registration."""
    clock = StageClock(timing_ms)
    arrays = MeshArrays.of(mesh)
    if arrays.semantic_colors is not None:
        arrays = dataclasses.replace(arrays, semantic_colors=np.ascontiguousarray(arrays.semantic_colors, np.uint8))
    clock.lap("normals")
    poses = np.zeros((0, 4, 4)) if scan_poses is None else np.asarray(scan_poses, np.float64).reshape(-1, 4, 4)
    artifacts = prepare_artifacts(Registration(arrays, model, list(keyframes or []), poses), methods, clock, progress)
    record = SceneRecord(scene_id, model, arrays, datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ"), artifacts)
    record.check()
    return record


def prepare_artifacts(registration: Registration, methods: list[Method[Any, Any]], clock: StageClock,
                      progress: Callable[[float], None] | None = None) -> dict[str, Artifacts]:
    """Each of `methods`' artifacts (in order: a composition after its parts) of one
    registration; progress: the fraction of the whole done, each method an equal share."""
    report = progress or (lambda _f: None)
    artifacts = {}
    for i, method in enumerate(methods):
        def step(f: float, i: int = i) -> None:
            report((i + min(max(f, 0.0), 1.0)) / len(methods))
        artifacts[method.name] = method.prepare(dataclasses.replace(registration, progress=step), clock)
    return artifacts


def load_record(record: SceneRecord, methods: list[Method[Any, Any]]) -> LoadedScene:
    """The worker's state of a scene for each of `methods` (in order) whose artifacts the
    record has, in the format this code writes, and whose requirements loaded; a method that
    cannot run here (its model is not installed, or its artifacts are of another format: the
    scene needs registering again) is left out and answers as unavailable."""
    scene = LoadedScene(record.scene_id, record.version, record.mesh, record.artifacts, record.model)
    for method in methods:
        if method.name not in record.artifacts or any(r not in scene.states for r in method.requires):
            continue
        if record.artifacts[method.name].format != method.format:
            log.warning("artifacts of another format", extra={
                "scene_id": record.scene_id, "method": method.name,
                "format": record.artifacts[method.name].format, "expected": method.format})
            continue
        try:
            scene.states[method.name] = method.load(scene)
        except MethodUnavailable:
            continue
    return scene
