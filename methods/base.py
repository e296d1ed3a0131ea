"""The interface every localisation method implements, and what flows through it.

A method turns a registered mesh into artifacts once per scene version (`prepare`), turns the
stored artifacts into what a worker keeps in memory (`load`), and answers frames with it
(`localize`). The store and the runtime see artifacts as named arrays plus JSON metadata and
never look inside them, so adding a method touches neither.

Configuration follows hloc: each method has a `Config` dataclass of algorithm knobs, a set of
named `presets` (nested dicts merged over the defaults), and `configure(name, presets, overrides)`
builds the config a deployment or an evaluation runs (`methods.configure`).
"""
from __future__ import annotations

import abc
import dataclasses
import functools
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Generic, TypeVar

import numpy as np

from core.geometry import Intrinsics, axis_rotation, rotation_error_deg
from core.gravity import TOLERANCE_DEG, Gravity
from core.mesh import MeshArrays
from core.timing import StageClock

C = TypeVar("C")
S = TypeVar("S")
T = TypeVar("T")

# The model a registration uses when it names none (a folder under the models directory).
DEFAULT_MODEL = "gatsloc-cpu"

# Below it an answer is 'limited'; chosen on validation frames of unseen rooms
# (`reloc eval --calibrate` prints what each threshold flags).
DEFAULT_THRESHOLD = 0.8


@dataclass
class Prior:
    """Where a query's camera probably is (the client's last answer, or its odometry).
    world_from_camera: (4, 4) float64 rigid; the answer may lie at most radius_m metres and
    angle_deg degrees from it; only: answer near it or not at all."""

    world_from_camera: np.ndarray
    radius_m: float = 0.5
    angle_deg: float = 30.0
    only: bool = False

    def holds(self, pose: np.ndarray | None) -> bool:
        """Whether pose (4, 4) lies within the radius and angle of the prior."""
        if pose is None:
            return False
        p = self.world_from_camera
        return bool(np.linalg.norm(pose[:3, 3] - p[:3, 3]) <= self.radius_m
                    and rotation_error_deg(p[:3, :3], pose[:3, :3]) <= self.angle_deg)

    def candidates(self) -> np.ndarray:
        """(K, 4, 4) poses to start a local search from: the prior itself, then the prior moved
        a third of the radius along each camera axis and turned a third of the angle about
        each (a tracker's last pose lags the camera by one frame's motion)."""
        step, turn = self.radius_m / 3.0, np.radians(self.angle_deg / 3.0)
        out = [self.world_from_camera]
        for axis in range(3):
            for sign in (-1.0, 1.0):
                moved = self.world_from_camera.copy()
                moved[:3, 3] += sign * step * self.world_from_camera[:3, axis]
                out.append(moved)
        for axis in range(3):
            for sign in (-1.0, 1.0):
                r = axis_rotation(axis, sign * turn)
                turned = self.world_from_camera.copy()
                turned[:3, :3] = self.world_from_camera[:3, :3] @ r
                out.append(turned)
        return np.stack(out)


@dataclass
class Frame:
    """One query. color: (H, W, 3) uint8; depth: (H, W) float32 metres registered to color,
    0 = no measurement; intrinsics: of color; prior: where the camera probably is, or None;
    gravity: the client's direction of gravity with the scene's up, or None (every answer then
    agrees with it within `core.gravity.TOLERANCE_DEG`)."""

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    prior: Prior | None = None
    gravity: Gravity | None = None

    @functools.cached_property
    def depth_coverage(self) -> float:
        """The share of pixels with a measurement (a frame's depth is not changed once made)."""
        return float(np.count_nonzero(self.depth > 0)) / max(self.depth.size, 1)


@dataclass
class Outcome:
    """world_from_camera: (4, 4) float64 or None; confidence in [0, 1]; status 'ok' |
    'limited' | 'failed'; reason: None for 'ok', else a stable word; timing_ms: per stage;
    method: the name of the method that answered; from_prior: the pose was found near the
    frame's prior, without a search of the whole scene."""

    world_from_camera: np.ndarray | None
    confidence: float
    status: str
    reason: str | None
    inliers: int
    timing_ms: dict[str, float] = field(default_factory=dict)
    correspondences: int = 0
    icp_fitness: float | None = None
    confidence_features: list[float] | None = None
    feature_names: tuple[str, ...] = ()
    method: str = ""
    from_prior: bool = False


def failed(reason: str, clock: StageClock, inliers: int = 0, correspondences: int = 0) -> Outcome:
    return Outcome(None, 0.0, "failed", reason, inliers, clock.times, correspondences)


def status_of(confidence: float, threshold: float, low_reason: str = "low_confidence") -> tuple[str, str | None]:
    return ("ok", None) if confidence >= threshold else ("limited", low_reason)


def clipped(confidence: float) -> float:
    """A model's output as a confidence: in [0, 1], 0 when it is not finite."""
    return float(np.clip(confidence, 0.0, 1.0)) if np.isfinite(confidence) else 0.0


@dataclass
class Registration:
    """What a scene is registered from. mesh: the validated mesh; model: the installed model
    the scene is registered with (methods that read networks use it); keyframes: real frames of
    the scene with known poses, [(colour or None, depth, intrinsics, world_from_camera)], that
    methods may learn from; scan_poses: (S, 4, 4) world_from_camera of the scan that came with
    the mesh or that it was fused from (none: (0, 4, 4)), where cameras are known to go;
    progress: called by a method's `prepare` with the fraction of its own work done (0..1), as
    often as it likes: a job's progress and ETA come from it, and a cancelled job stops there
    (the callback raises)."""

    mesh: MeshArrays
    model: str = ""
    keyframes: list[tuple[np.ndarray | None, np.ndarray, Intrinsics, np.ndarray]] = field(default_factory=list)
    scan_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    progress: Callable[[float], None] = field(default=lambda _fraction: None, repr=False)


class MethodUnavailable(RuntimeError):
    """The method cannot answer in this worker (a model it reads is not installed)."""


@dataclass
class Artifacts:
    """What a method keeps of one scene version. arrays: name -> array (names without '.' or
    ':'); meta: JSON-able; format: the method's artifact format, so that a worker running
    newer code can tell a record it cannot read."""

    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)
    format: int = 1

    @property
    def nbytes(self) -> int:
        return int(sum(a.nbytes for a in self.arrays.values()))


class LoadedScene:
    """One scene version in one worker: the mesh, each method's artifacts, each method's
    loaded state, and a memo that lets methods share what they build from the same mesh
    (the ICP targets) instead of holding it twice."""

    def __init__(self, scene_id: str, version: int, mesh: MeshArrays, artifacts: dict[str, Artifacts],
                 model: str = "") -> None:
        self.scene_id, self.version, self.mesh, self.model = scene_id, version, mesh, model
        self.artifacts = artifacts
        self.states: dict[str, Any] = {}
        self._shared: dict[str, Any] = {}
        self._lock = threading.Lock()

    def shared(self, key: str, build: Callable[[], T]) -> T:
        """The object built under `key` for this scene, built on first use (one builder runs;
        other threads asking meanwhile wait for it)."""
        with self._lock:
            if key not in self._shared:
                self._shared[key] = build()
            return self._shared[key]  # type: ignore[no-any-return]

    def state(self, method: str) -> Any:
        return self.states[method]


class Method(abc.ABC, Generic[C, S]):
    """A localisation method. Subclasses set `name`, `Config` and `presets`, and implement
    `prepare`, `load` and `answer`.

    requires: other methods whose artifacts and state this one reads (a composition);
    needs_models: whether it reads the installed ONNX models (`Resources.models`);
    learns: whether its `prepare` is per-scene learning (minutes of network work over the
    mesh) that runs as a `learn` job after the registration, instead of inside it: the scene
    answers with the other methods meanwhile. A composition of a method that learns is
    prepared with it (`methods.learned`); answers_without_depth: it localises from colour
    alone, and answers a frame that comes without depth whatever method the request named.
    """

    name: ClassVar[str]
    Config: ClassVar[type]
    presets: ClassVar[dict[str, dict[str, Any]]] = {"default": {}}
    requires: ClassVar[tuple[str, ...]] = ()
    needs_models: ClassVar[bool] = False
    learns: ClassVar[bool] = False
    answers_without_depth: ClassVar[bool] = False
    format: ClassVar[int] = 1

    def __init__(self, config: C, resources: Resources | None = None) -> None:
        self.config = config
        self.resources = resources or Resources()

    @abc.abstractmethod
    def prepare(self, registration: Registration, clock: StageClock) -> Artifacts:
        """The artifacts of one scene version (registration; may take seconds)."""

    @abc.abstractmethod
    def load(self, scene: LoadedScene) -> S:
        """This method's in-memory state for a scene, from its stored artifacts."""

    @abc.abstractmethod
    def answer(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome:
        """The pose of one frame (its depth coverage already checked)."""

    def track(self, frame: Frame, scene: LoadedScene, clock: StageClock) -> Outcome | None:  # noqa: ARG002
        """The pose of a frame with a prior, searched near the prior only (no global search),
        or None when the method has no such search."""
        return None

    def localize(self, frame: Frame, scene: LoadedScene) -> Outcome:
        """answer(), after the check every method shares: a frame with too little depth gets
        no pose ('depth_mostly_missing'). With a prior, first `track`: its answer stands when
        it is 'ok' and near the prior; else the whole scene is searched (`answer`), unless the
        prior says only near it ('not_near_prior' when nothing fits there). A wrong prior
        costs a local search, and changes the answer only where a pose near it fits well
        enough to be 'ok'. With gravity, a pose that disagrees with it by more than
        `core.gravity.TOLERANCE_DEG` is at best 'limited' (reason 'gravity_mismatch'): the
        methods search only poses that agree, and this check holds every method to it."""
        clock = StageClock()
        min_valid = float(getattr(self.config, "min_valid_depth", 0.0))
        prior = frame.prior
        if frame.depth_coverage < min_valid:
            out = failed("depth_mostly_missing", clock)
        elif prior is None:
            out = self.answer(frame, scene, clock)
        else:
            # the local search's stages on a clock of their own, "track" the whole of it
            near_clock = StageClock()
            near = self.track(frame, scene, near_clock)
            track_ms = round(sum(near_clock.times.values()), 3)
            clock = StageClock({"track": track_ms})
            if near is not None and near.status == "ok" and prior.holds(near.world_from_camera):
                out, out.from_prior = near, True
                out.timing_ms = {**near_clock.times, "track": track_ms}
            elif prior.only and near is not None:
                out = failed("not_near_prior", clock)
            else:
                out = self.answer(frame, scene, clock)
                if prior.only and not prior.holds(out.world_from_camera):
                    out = failed("not_near_prior", clock)
        gravity = frame.gravity
        if gravity is not None and out.world_from_camera is not None \
                and float(gravity.angle_deg(out.world_from_camera)) > TOLERANCE_DEG:
            out.status, out.reason = "limited", "gravity_mismatch"
            out.confidence = min(out.confidence, 0.5)
        out.method = self.name
        return out


@dataclass
class Resources:
    """What a worker has loaded once for every scene: the ONNX model bundles by name, and the
    models directory methods load their own networks from ('' = the repository's)."""

    models: dict[str, Any] = field(default_factory=dict)
    default_model: str = ""
    models_dir: str = ""

    def model(self, name: str | None) -> Any:
        name = name or self.default_model
        if name not in self.models:
            raise KeyError(name)
        return self.models[name]


def merge(conf: T, overrides: dict[str, Any]) -> T:
    """A copy of dataclass `conf` with `overrides` applied; nested dataclasses take nested
    dicts. An unknown key is a ValueError (a typo must not pass silently)."""
    if not overrides:
        return conf
    names = {f.name for f in dataclasses.fields(conf)}  # type: ignore[arg-type]
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in names:
            raise ValueError(f"{type(conf).__name__} has no field {key!r}")
        current = getattr(conf, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[key] = merge(current, value)
        elif isinstance(current, tuple) and isinstance(value, list):
            changes[key] = tuple(value)
        else:
            changes[key] = value
    return dataclasses.replace(conf, **changes)  # type: ignore[type-var]


def describe(conf: Any) -> dict[str, Any]:
    """A JSON-able dict of a config, nested configs as dicts (evaluation signatures record it)."""
    out: dict[str, Any] = dataclasses.asdict(conf)
    return out
