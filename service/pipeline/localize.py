"""One RGB-D frame + a prepared scene -> a pose, its confidence and status.

A short list of timed stages, shared by the HTTP route and `reloc eval`. Three methods:

- 'views' (default): the scene's view index gives the nearest rendered views, ICP from their
  poses gives the pose (`service.pipeline.retrieve`): thumbnail -> retrieve -> verify ->
  refine -> confidence. It needs no network and transfers to any mesh.
- 'paper': GATs-Loc as published: preprocess -> encode -> route -> correspond -> solve_pose ->
  refine_icp -> confidence.
- 'hybrid': the paper's RANSAC pose joins the retrieved views as one more ICP candidate.

`reloc eval` decides the default (the model card has the figures of all three). A scene
registered without a view index is localised with 'paper', one without vertex embeddings with
'views'.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.geometry import Intrinsics
from service.pipeline.confidence import (AMBIGUITY_MARGIN, AMBIGUOUS_CONFIDENCE, DEFAULT_THRESHOLD, FEATURES,
                                         VIEW_FEATURES, VIEWS_PATH, confidence_features, load_model, pose_confidence,
                                         view_confidence_features)
from service.pipeline.correspond import correspondences
from service.pipeline.encoders import ModelBundle
from service.pipeline.icp import IcpConfig, icp_source_points, refine_icp
from service.pipeline.ransac import RansacConfig, solve_pose
from service.pipeline.retrieve import RetrieveConfig, localize_by_views
from service.pipeline.routing import RoutingConfig, route
from service.pipeline.timing import StageClock
from service.scene.registration import PreparedScene


def reads_embeddings(method: str) -> bool:
    """Whether `method` uses the vertex embeddings of a scene with a view index."""
    return method != "views"


@dataclass
class LocalizeConfig:
    """confidence_threshold: below it a pose is 'limited'; min_valid_depth: fraction of pixels
    with depth below which no pose is tried ('depth_mostly_missing'); ambiguity_margin: see
    AMBIGUITY_MARGIN ('views'; 0 turns it off); icp: refine or not."""

    confidence_threshold: float = DEFAULT_THRESHOLD
    min_valid_depth: float = 0.05
    ambiguity_margin: float = AMBIGUITY_MARGIN
    icp: bool = True
    seed: int = 0
    method: str = "views"
    retrieve: RetrieveConfig | None = None
    routing: RoutingConfig | None = None
    ransac: RansacConfig | None = None
    icp_config: IcpConfig | None = None


@dataclass
class LocalizeOutcome:
    """world_from_camera: (4, 4) float64 or None; confidence in [0, 1]; status 'ok' | 'limited' |
    'failed'; reason: None for 'ok', else a stable word; timing_ms: per stage."""

    world_from_camera: np.ndarray | None
    confidence: float
    status: str
    reason: str | None
    inliers: int
    timing_ms: dict[str, float] = field(default_factory=dict)
    correspondences: int = 0
    icp_fitness: float | None = None
    confidence_features: list[float] | None = None
    feature_names: tuple[str, ...] = FEATURES


def _failed(reason: str, clock: StageClock, inliers: int = 0, n_corr: int = 0) -> LocalizeOutcome:
    return LocalizeOutcome(None, 0.0, "failed", reason, inliers, clock.times, n_corr)


def localize(bundle: ModelBundle, scene: PreparedScene, color: np.ndarray, depth: np.ndarray,
             intr: Intrinsics, config: LocalizeConfig | None = None) -> LocalizeOutcome:
    """color: (H, W, 3) uint8; depth: (H, W) float32 metres registered to color, 0 = none;
    intr: of color. The pose maps OpenCV camera points into the scene's mesh frame."""
    cfg = config or LocalizeConfig()
    clock = StageClock()
    coverage = float(np.count_nonzero(depth > 0)) / max(depth.size, 1)
    if coverage < cfg.min_valid_depth:
        return _failed("depth_mostly_missing", clock)
    method = cfg.method if scene.views is not None else "paper"
    if method != "views" and not scene.has_embeddings:
        method = "views"   # registered without embeddings (service.settings `embeddings`): it has a view index
    if method == "views":
        return _localize_views(scene, color, depth, intr, cfg, clock, coverage)
    if method not in ("paper", "hybrid"):
        raise ValueError(f"unknown localisation method {method!r}")
    record = scene.record

    netframe = bundle.prepare(color, depth, intr)
    clock.lap("preprocess")
    image_embedding = bundle.encode_image(netframe)
    clock.lap("encode")
    routed = route(bundle, scene.embedding_levels(bundle.level_dims), image_embedding, cfg.routing)
    clock.lap("route")
    corr = correspondences(routed, netframe, record.vertices, record.static)
    clock.lap("correspond")
    estimate = solve_pose(corr.camera_points, corr.world_points, corr.static, corr.weights, cfg.ransac,
                          np.random.default_rng(cfg.seed))
    clock.lap("solve_pose")
    if method == "hybrid":
        extra = None if estimate.world_from_camera is None else estimate.world_from_camera[None]
        return _localize_views(scene, color, depth, intr, cfg, clock, coverage, extra, len(corr))
    if estimate.world_from_camera is None:
        return _failed(estimate.reason or "no_hypothesis", clock, estimate.inliers, len(corr))

    world_from_camera = estimate.world_from_camera
    icp_fitness = icp_rmse = None
    if cfg.icp and len(scene.icp_target):
        source = icp_source_points(depth, intr, cfg.icp_config, np.random.default_rng(cfg.seed))
        refined = refine_icp(world_from_camera, source, scene.icp_target, cfg.icp_config)
        icp_fitness, icp_rmse = refined.fitness, refined.rmse
        if refined.improved:
            world_from_camera = refined.world_from_camera
    clock.lap("refine_icp")
    stats = (estimate.inliers, estimate.static_count, estimate.inlier_rmse, icp_fitness, icp_rmse, coverage)
    confidence = pose_confidence(*stats)
    confidence = float(np.clip(confidence, 0.0, 1.0)) if np.isfinite(confidence) else 0.0
    clock.lap("confidence")
    status, reason = ("ok", None) if confidence >= cfg.confidence_threshold else ("limited", "low_confidence")
    return LocalizeOutcome(world_from_camera, confidence, status, reason, int(estimate.inliers),
                           clock.times, len(corr), icp_fitness, confidence_features(*stats).tolist())


def _localize_views(scene: PreparedScene, color: np.ndarray, depth: np.ndarray, intr: Intrinsics,
                    cfg: LocalizeConfig, clock: StageClock, coverage: float, extra_poses: np.ndarray | None = None,
                    n_corr: int = 0) -> LocalizeOutcome:
    """The 'views' method (and the end of 'hybrid'): retrieval + verified ICP + confidence."""
    out = localize_by_views(scene.views, scene.icp_target, color, depth, intr, np.random.default_rng(cfg.seed),
                            cfg.retrieve, extra_poses, scene.full_target)
    clock.merge(out.timing_ms)
    if out.world_from_camera is None:
        return _failed("no_hypothesis", clock, 0, n_corr)
    feats = view_confidence_features(out.fitness, out.rmse, out.photometric, out.margin, coverage, out.source_points,
                                     out.constraint)
    confidence = float(load_model(VIEWS_PATH, VIEW_FEATURES).predict(feats))
    confidence = float(np.clip(confidence, 0.0, 1.0)) if np.isfinite(confidence) else 0.0
    ambiguous = out.margin < cfg.ambiguity_margin
    if ambiguous:
        confidence = min(confidence, AMBIGUOUS_CONFIDENCE)
    clock.lap("confidence")
    status, reason = ("ok", None) if confidence >= cfg.confidence_threshold else \
        ("limited", "ambiguous" if ambiguous else "low_confidence")
    return LocalizeOutcome(out.world_from_camera, confidence, status, reason, out.inliers, clock.times,
                           n_corr, out.fitness, feats.tolist(), VIEW_FEATURES)
