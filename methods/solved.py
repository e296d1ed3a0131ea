"""The end every correspondence method shares: a RANSAC pose refined by ICP against the scene's
static surfaces, a confidence from the solver's and the fit's statistics, and the Outcome."""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from core.icp import IcpConfig, IcpTarget, icp_source_points, refine_icp
from core.ransac import PoseEstimate
from core.timing import StageClock
from methods.base import Frame, Outcome, clipped, failed, status_of

# (inliers, static_count, inlier_rmse, icp_fitness, icp_rmse, depth_coverage) -> ...
Stats = tuple[int, int, float, float | None, float | None, float]


def refined_outcome(frame: Frame, estimate: PoseEstimate, correspondences: int, target: IcpTarget, icp: bool,
                    icp_config: IcpConfig, seed: int, threshold: float, clock: StageClock,
                    confidence: Callable[..., float], features: Callable[..., np.ndarray],
                    feature_names: tuple[str, ...],
                    anchors: tuple[np.ndarray, np.ndarray] | None = None) -> Outcome:
    """The answer of a RANSAC estimate: ICP (kept only when it improves the fit; anchors, the
    (camera, world) points the pose came from, stop it sliding away from them), then the
    confidence and status."""
    if estimate.world_from_camera is None:
        return failed(estimate.reason or "no_hypothesis", clock, estimate.inliers, correspondences)
    world_from_camera = estimate.world_from_camera
    icp_fitness = icp_rmse = None
    if icp and len(target):
        source = icp_source_points(frame.depth, frame.intrinsics, icp_config, np.random.default_rng(seed))
        a_cam, a_world = anchors if anchors is not None else (None, None)
        refined = refine_icp(world_from_camera, source, target, icp_config, a_cam, a_world)
        icp_fitness, icp_rmse = refined.fitness, refined.rmse
        if refined.improved:
            world_from_camera = refined.world_from_camera
    clock.lap("refine_icp")
    stats: Stats = (estimate.inliers, estimate.static_count, estimate.inlier_rmse, icp_fitness, icp_rmse,
                    frame.depth_coverage)
    conf = clipped(confidence(*stats))
    clock.lap("confidence")
    status, reason = status_of(conf, threshold)
    return Outcome(world_from_camera, conf, status, reason, int(estimate.inliers), clock.times, correspondences,
                   icp_fitness, features(*stats).tolist(), feature_names)
