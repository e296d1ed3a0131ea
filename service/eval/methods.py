"""The localisation methods `reloc eval` compares, behind one small interface.

- 'ours': the service's pipeline (`service.pipeline.localize.localize` after
  `service.scene.registration.prepare_scene`), exactly what the HTTP route runs: its default
  method, view retrieval + verified ICP.
- 'paper': the same with the GATs-Loc routing as published; 'hybrid': both (the paper's pose
  as one more ICP candidate).
- 'oracle': ground-truth correspondences (optionally noisy, with outliers) -> solve_pose ->
  ICP -> confidence: the solver measured apart from the network.
- 'fpfh': open3d FPFH + RANSAC global registration + ICP.
- 'retrieval': render-and-retrieve + ICP.

Each method is prepared once per scene (`prepare`) and then localises frames; `localize`
returns a plain dict: world_from_camera (4, 4) | None, confidence, reason, inliers, timing_ms,
and for the solver-based methods the confidence `features` used by `--calibrate`.
"""
from __future__ import annotations

import time
import zlib
from dataclasses import dataclass

import numpy as np

from scenes.dataset import Frame, SceneMesh
from service.geometry import Intrinsics
from service.pipeline.confidence import confidence_features, pose_confidence
from service.pipeline.icp import IcpConfig, IcpTarget, icp_source_points, refine_icp
from service.pipeline.ransac import RansacConfig, solve_pose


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
    def build(cls, name: str, mesh: SceneMesh, intr: Intrinsics) -> "SceneAssets":
        static = ~np.asarray(mesh.movable, dtype=bool)
        return cls(name, mesh, static, IcpTarget.from_mesh(mesh.vertices, mesh.faces, static), intr)


def frame_rng(seed: int, name: str) -> np.random.Generator:
    """A generator fixed by the frame's name, so a resumed evaluation repeats the same draws."""
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def _no_pose(reason: str, times: dict | None = None, inliers: int = 0) -> dict:
    return {"world_from_camera": None, "confidence": 0.0, "reason": reason, "inliers": inliers,
            "status": "failed", "timing_ms": times or {}}


class OracleMethod:
    """Ground-truth correspondences through the same solver and ICP as the pipeline."""

    name = "oracle"

    def __init__(self, noise: float = 0.01, outliers: float = 0.5, ransac: RansacConfig | None = None,
                 icp: IcpConfig | None = None, use_icp: bool = True, seed: int = 0) -> None:
        from service.eval.oracle import OracleConfig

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
        from service.eval.oracle import oracle_correspondences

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
    """The service's pipeline, through the same `localize` as the HTTP service; `pipeline`
    picks its method ('views' is the default, named 'ours')."""

    def __init__(self, model: str | None = None, models_root: str = "models", seed: int = 0,
                 pipeline: str = "views", keyframes: str = "") -> None:
        try:
            from service.pipeline.encoders import DEFAULT_MODEL, ModelBundle, available_models
            from service.pipeline.localize import LocalizeConfig, localize
            from service.scene.registration import PreparedScene, prepare_scene
        except ImportError as exc:  # the pipeline is built by another part of the project
            raise RuntimeError(f"method 'ours' needs the localisation pipeline, which failed to import: {exc}") from exc
        models = available_models(models_root)
        name = model or DEFAULT_MODEL
        if name not in models:
            raise RuntimeError(f"method 'ours': model {name!r} is not installed under {models_root}/ "
                               f"(installed: {sorted(models) or 'none'}); pass --model NAME")
        self.model_name = name
        self.model_dir = models[name]
        self.bundle = ModelBundle.load(models[name])
        self._localize, self._config = localize, LocalizeConfig(seed=seed, method=pipeline)
        self.pipeline = pipeline
        self.keyframes = keyframes    # e.g. 'train/5': every 5th frame of the train split as views
        self.name = {"views": "ours"}.get(pipeline, pipeline) + ("+keyframes" if keyframes else "")
        self._prepare_scene, self._prepared_cls = prepare_scene, PreparedScene
        self.scene = None
        self.seed = seed

    def signature(self) -> str:
        import hashlib
        import os

        meta = getattr(self.bundle, "meta", {}) or {}
        # Retrained weights under the same name must not reuse cached frames; the model card and
        # figures beside them may change without invalidating anything.
        files = sorted((f, os.path.getsize(os.path.join(self.model_dir, f)), int(os.path.getmtime(os.path.join(self.model_dir, f))))
                       for f in os.listdir(self.model_dir)
                       if f.endswith((".onnx", ".npz")) and os.path.isfile(os.path.join(self.model_dir, f)))
        stamp = hashlib.sha1(repr(files).encode()).hexdigest()[:10]
        from dataclasses import asdict

        from service.pipeline.retrieve import RetrieveConfig
        from service.scene.views import ViewIndexConfig

        settings = hashlib.sha1(repr((sorted(asdict(RetrieveConfig()).items()), sorted(asdict(ViewIndexConfig()).items())
                                      )).encode()).hexdigest()[:10]
        status = f":status={self._config.confidence_threshold},{self._config.ambiguity_margin}"
        return (f"{self.name}:model={self.model_name}:version={meta.get('version', '')}:files={stamp}:seed={self.seed}"
                f":views={settings}:keyframes={self.keyframes}" + status)

    def prepare(self, assets: SceneAssets) -> None:
        m = assets.mesh
        record = self._prepare_scene(m.vertices, m.faces, m.colors, m.semantic_colors, m.movable, m.up, self.bundle,
                                     scene_id=assets.name, model_name=self.model_name, keyframes=assets.keyframes)
        self.scene = self._prepared_cls.from_record(record)

    def localize(self, frame: Frame) -> dict:
        out = self._localize(self.bundle, self.scene, frame.color, frame.depth, frame.intrinsics, self._config)
        result = {"world_from_camera": out.world_from_camera, "confidence": float(out.confidence),
                  "reason": out.reason, "inliers": int(out.inliers), "status": out.status,
                  "timing_ms": dict(out.timing_ms), "icp_fitness": getattr(out, "icp_fitness", None)}
        feats = getattr(out, "confidence_features", None)
        if feats is not None:
            result["features"] = [float(x) for x in feats]
            result["feature_names"] = list(out.feature_names)
        return result


class FpfhMethod:
    name = "fpfh"

    def __init__(self, seed: int = 0) -> None:
        from service.eval.fpfh import FpfhBaseline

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
        from service.eval.retrieval import RetrievalBaseline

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


METHOD_NAMES = ("ours", "paper", "hybrid", "oracle", "fpfh", "retrieval")
