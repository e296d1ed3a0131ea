"""The localisation methods `reloc eval` compares, behind one small interface.

- 'ours': the service's default method ('views': view retrieval + verified ICP), registered
  and localised as the HTTP route does it (`service.scene.registration`).
- 'paper': the same with the GATs-Loc routing as published; 'hybrid': both (the paper's pose
  as one more ICP candidate).
- 'oracle': ground-truth correspondences (optionally noisy, with outliers) -> solve_pose ->
  ICP -> confidence: the solver measured apart from the network.
- 'fpfh': open3d FPFH + RANSAC global registration + ICP.
- 'retrieval': render-and-retrieve + ICP.

Each method is prepared once per scene (`prepare`) and then localises frames; `localize`
returns a plain dict: world_from_camera (4, 4) | None, confidence, reason, inliers, timing_ms,
and, from the methods that compute them, the confidence `features` (with their
`feature_names`) that `--calibrate` fits.
"""
from __future__ import annotations

import time
import zlib
from dataclasses import dataclass

import numpy as np

from core.geometry import Intrinsics, invert_rigid
from core.icp import IcpConfig, IcpTarget, icp_source_points, refine_icp
from core.ransac import RansacConfig, solve_pose
from methods.paper.confidence import confidence_features, pose_confidence
from scenes.dataset import Frame, SceneMesh


@dataclass
class SceneAssets:
    """What several methods share per scene: the registered mesh, its static mask and the ICP
    target over the static vertices (built once)."""

    name: str
    mesh: SceneMesh
    static: np.ndarray
    icp_target: IcpTarget
    intrinsics: Intrinsics
    keyframes: list | None = None   # [(colour, depth, intrinsics, world_from_camera)] of mapping frames

    @classmethod
    def build(cls, name: str, mesh: SceneMesh, intr: Intrinsics) -> SceneAssets:
        static = ~np.asarray(mesh.movable, dtype=bool)
        return cls(name, mesh, static, IcpTarget.from_mesh(mesh.vertices, mesh.faces, static), intr)


def frame_rng(seed: int, name: str) -> np.random.Generator:
    """A generator fixed by the frame's name, so a resumed evaluation repeats the same draws."""
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def _no_pose(reason: str, times: dict | None = None, inliers: int = 0) -> dict:
    return {"world_from_camera": None, "confidence": 0.0, "reason": reason, "inliers": inliers,
            "status": "failed", "timing_ms": times or {}}


class OracleMethod:
    """Ground-truth correspondences through the same solver, ICP and confidence as the paper method."""

    name = "oracle"

    def __init__(self, noise: float = 0.01, outliers: float = 0.5, ransac: RansacConfig | None = None,
                 icp: IcpConfig | None = None, use_icp: bool = True, seed: int = 0) -> None:
        from tools.eval.oracle import OracleConfig

        self.oracle_cfg = OracleConfig(noise=noise, outliers=outliers)
        self.ransac, self.icp, self.use_icp, self.seed = ransac, icp, use_icp, seed
        self.assets: SceneAssets | None = None

    def signature(self) -> str:
        import hashlib
        from dataclasses import asdict

        r = self.ransac or RansacConfig()
        # Every solver and ICP setting, so that cached frames of other settings are not reused.
        settings = hashlib.sha1(repr((sorted(asdict(r).items()), sorted(asdict(self.icp or IcpConfig()).items()),
                                      sorted(asdict(self.oracle_cfg).items()))).encode()).hexdigest()[:10]
        return (f"oracle:noise={self.oracle_cfg.noise}:outliers={self.oracle_cfg.outliers}:score={r.score}:"
                f"draws={r.max_draws}:refine={r.refine_iterations}:icp={self.use_icp}:seed={self.seed}:{settings}")

    def prepare(self, assets: SceneAssets) -> None:
        self.assets = assets

    def localize(self, frame: Frame) -> dict:
        from tools.eval.oracle import oracle_correspondences

        assert self.assets is not None, "prepare() first"
        if frame.world_from_camera is None:
            return _no_pose("no_ground_truth")
        rng = frame_rng(self.seed, frame.name)
        times: dict[str, float] = {}
        t = time.perf_counter()
        corr = oracle_correspondences(self.assets.mesh.vertices, self.assets.static, frame.depth, frame.intrinsics,
                                      frame.world_from_camera, self.oracle_cfg, rng)
        times["correspond"] = (time.perf_counter() - t) * 1000.0
        return solve_and_refine(corr.camera_points, corr.world_points, corr.static, corr.weights, frame,
                                self.assets.icp_target, self.ransac, self.icp if self.use_icp else None, rng, times,
                                use_icp=self.use_icp)


def solve_and_refine(camera_points: np.ndarray, world_points: np.ndarray, static: np.ndarray, weights: np.ndarray,
                     frame: Frame, target: IcpTarget, ransac: RansacConfig | None, icp: IcpConfig | None,
                     rng: np.random.Generator, times: dict[str, float], use_icp: bool = True) -> dict:
    """solve_pose -> refine_icp -> pose_confidence on given correspondences (timed)."""
    t = time.perf_counter()
    est = solve_pose(camera_points, world_points, static, weights, ransac, rng)
    times["solve_pose"] = (time.perf_counter() - t) * 1000.0
    if est.world_from_camera is None:
        return _no_pose(est.reason or "no_hypothesis", times, est.inliers)
    pose = est.world_from_camera
    fitness = rmse = None
    t = time.perf_counter()
    if use_icp and len(target):
        source = icp_source_points(frame.depth, frame.intrinsics, icp, rng)
        inl = est.inlier_mask
        res = refine_icp(pose, source, target, icp, camera_points[inl], world_points[inl])
        fitness, rmse = res.fitness, res.rmse
        if res.improved:
            pose = res.world_from_camera
    times["refine_icp"] = (time.perf_counter() - t) * 1000.0
    coverage = float(np.count_nonzero(frame.depth > 0)) / max(frame.depth.size, 1)
    feats = confidence_features(est.inliers, est.static_count, est.inlier_rmse, fitness, rmse, coverage)
    conf = pose_confidence(est.inliers, est.static_count, est.inlier_rmse, fitness, rmse, coverage)
    return {"world_from_camera": pose, "confidence": conf, "reason": None, "inliers": est.inliers,
            "status": "ok", "timing_ms": times, "features": feats.tolist(), "icp_fitness": fitness}


class OursMethod:
    """A method of the service (`methods.REGISTRY`), registered and localised exactly as the
    HTTP service does it; `pipeline` names it ('views', the default method, is named 'ours')
    and `preset` its algorithm preset (RELOC_PRESET syntax). gravity_noise: when not None,
    each query carries its true gravity turned by this many degrees in a direction drawn per
    frame, as a client's IMU reports it (`gravity_reading`). rgb_only: the queries carry no
    depth (in the service a method that localises from colour alone answers them)."""

    def __init__(self, model: str | None = None, models_root: str = "models", seed: int = 0,
                 pipeline: str = "views", keyframes: str = "", preset: str = "",
                 gravity_noise: float | None = None, rgb_only: bool = False) -> None:
        import methods as registry
        from methods.base import DEFAULT_MODEL, Resources
        from methods.paper.encoders import ModelBundle, available_models
        from service.scene.registration import load_record, prepare_record

        names = registry.with_requirements([pipeline])
        self.presets = registry.parse_presets(preset, names)
        needs_models = any(registry.method_class(n).needs_models for n in names)
        self.model_name = model or DEFAULT_MODEL
        self.model_dir = ""
        self.resources_dir = models_root
        bundles = {}
        if needs_models:
            models = available_models(models_root)
            if self.model_name not in models:
                raise RuntimeError(f"method {pipeline!r}: model {self.model_name!r} is not installed under "
                                   f"{models_root}/ (installed: {sorted(models) or 'none'}); pass --model NAME")
            self.model_dir = models[self.model_name]
            bundles[self.model_name] = ModelBundle.load(self.model_dir)
        resources = Resources(bundles, self.model_name, models_dir=models_root)
        overrides = {n: {r: {"seed": seed} for r in registry.method_class(n).requires} or {"seed": seed}
                     for n in names}
        self.methods = [registry.build(n, self.presets, resources, overrides.get(n)) for n in names]
        self.method = self.methods[-1]
        self.pipeline = pipeline
        self.keyframes = keyframes    # e.g. 'train/5': every 5th frame of the train split as views
        self.gravity_noise = gravity_noise
        self.rgb_only = rgb_only
        self.name = {"views": "ours"}.get(pipeline, pipeline) + ("+keyframes" if keyframes else "") + \
            ("+gravity" if gravity_noise is not None else "") + ("+rgb-only" if rgb_only else "")
        self._prepare, self._load = prepare_record, load_record
        self.scene = None
        self.seed = seed

    def signature(self) -> str:
        import hashlib
        import json
        import os

        from methods.base import describe

        stamp = ""
        for m in self.methods:
            encoder = getattr(m.config, "encoder", None)
            path = os.path.join(self.resources_dir, str(encoder), "grid_encoder.onnx") if encoder else ""
            if path and os.path.exists(path):
                stamp += f":encoder={encoder}:{os.path.getsize(path)}:{int(os.path.getmtime(path))}"
        if self.model_dir:
            # Retrained weights under the same name must not reuse cached frames; the model card
            # and figures beside them may change without invalidating anything.
            files = sorted((f, os.path.getsize(os.path.join(self.model_dir, f)),
                            int(os.path.getmtime(os.path.join(self.model_dir, f))))
                           for f in os.listdir(self.model_dir)
                           if f.endswith((".onnx", ".npz")) and os.path.isfile(os.path.join(self.model_dir, f)))
            stamp = f":model={self.model_name}:files={hashlib.sha1(repr(files).encode()).hexdigest()[:10]}"
        configs = json.dumps({m.name: describe(m.config) for m in self.methods}, sort_keys=True, default=str)
        presets = ",".join(f"{k}={v}" for k, v in sorted(self.presets.items()))
        return (f"{self.name}:preset={presets}{stamp}:seed={self.seed}:keyframes={self.keyframes}"
                f":gravity={self.gravity_noise}:rgb_only={self.rgb_only}"
                f":config={hashlib.sha1(configs.encode()).hexdigest()[:10]}")

    def prepare(self, assets: SceneAssets) -> None:
        record = self._prepare(assets.mesh, self.methods, assets.name, self.model_name,
                               assets.keyframes if self.keyframes else None)
        record.version = 1
        self.scene = self._load(record, self.methods)

    def localize(self, frame: Frame) -> dict:
        from core.gravity import Gravity
        from methods.base import Frame as Query

        gravity = None
        if self.gravity_noise is not None and frame.world_from_camera is not None:
            up = self.scene.mesh.up
            reading = gravity_reading(frame.world_from_camera, up, self.gravity_noise, frame_seed(frame))
            gravity = Gravity.of(reading, up)
        depth, intr = frame.depth, frame.intrinsics
        if self.rgb_only:
            depth, intr = np.zeros_like(frame.depth), frame.color_intrinsics or frame.intrinsics
        out = self.method.localize(Query(frame.color, depth, intr, None, gravity), self.scene)
        pose = out.world_from_camera
        if self.rgb_only and pose is not None and frame.depth_from_color is not None:
            # the answer is the colour camera's pose, the ground truth the depth camera's
            pose = pose @ invert_rigid(frame.depth_from_color)
        result = {"world_from_camera": pose, "confidence": float(out.confidence),
                  "reason": out.reason, "inliers": int(out.inliers), "status": out.status,
                  "timing_ms": dict(out.timing_ms), "icp_fitness": out.icp_fitness}
        if out.confidence_features is not None:
            result["features"] = [float(x) for x in out.confidence_features]
            result["feature_names"] = list(out.feature_names)
        return result


def gravity_reading(world_from_camera: np.ndarray, up: np.ndarray, noise_deg: float, seed: int) -> np.ndarray:
    """(3,) the true direction of gravity in camera coordinates, turned by noise_deg about an
    axis perpendicular to it drawn from seed."""
    true = world_from_camera[:3, :3].T @ -(up / np.linalg.norm(up))
    rng = np.random.default_rng(seed)
    axis = np.cross(true, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    a = np.radians(noise_deg)
    # Rodrigues, the axis perpendicular to the vector turned
    out: np.ndarray = true * np.cos(a) + np.cross(axis, true) * np.sin(a)
    return out


def frame_seed(frame: Frame) -> int:
    """A seed of the frame's pose: the same frame draws the same noise in every run."""
    return zlib.crc32(np.ascontiguousarray(frame.world_from_camera).tobytes())


class FpfhMethod:
    name = "fpfh"

    def __init__(self, seed: int = 0) -> None:
        from tools.eval.fpfh import FpfhBaseline

        self.impl = FpfhBaseline()
        self.seed = seed

    def signature(self) -> str:
        from dataclasses import asdict

        return f"fpfh:seed={self.seed}:{sorted(asdict(self.impl.cfg).items())}"

    def prepare(self, assets: SceneAssets) -> None:
        self.impl.prepare(assets.icp_target)

    def localize(self, frame: Frame) -> dict:
        out = self.impl.localize(frame.color, frame.depth, frame.intrinsics, frame_rng(self.seed, frame.name))
        out["status"] = "ok" if out["world_from_camera"] is not None else "failed"
        return out


class RetrievalMethod:
    name = "retrieval"

    def __init__(self, cache_dir: str = "data/cache", seed: int = 0) -> None:
        from tools.eval.retrieval import RetrievalBaseline

        self.impl = RetrievalBaseline(cache_dir=cache_dir)
        self.seed = seed

    def signature(self) -> str:
        from dataclasses import asdict

        return f"retrieval:seed={self.seed}:{sorted(asdict(self.impl.cfg).items())}"

    def prepare(self, assets: SceneAssets) -> None:
        m = assets.mesh
        self.impl.prepare(m.vertices, m.faces, m.colors, m.up, assets.intrinsics, assets.icp_target, label=assets.name)

    def localize(self, frame: Frame) -> dict:
        out = self.impl.localize(frame.color, frame.depth, frame.intrinsics, frame_rng(self.seed, frame.name))
        out["status"] = "ok" if out["world_from_camera"] is not None else "failed"
        return out


METHOD_NAMES = ("ours", "paper", "hybrid", "gatsloc", "colour", "oracle", "fpfh", "retrieval")
