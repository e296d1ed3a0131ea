"""The paper method's confidence: a logistic model of its RANSAC and ICP statistics."""
from __future__ import annotations

import math
import os

import numpy as np

from core.confidence import ConfidenceModel, finite, load_model

FEATURES = ("log_inliers", "inlier_ratio", "inlier_rmse", "icp_fitness", "icp_rmse", "depth_coverage")
PATH = os.path.join(os.path.dirname(__file__), "confidence.json")


def prior() -> ConfidenceModel:
    return ConfidenceModel([1.5, 2.0, -2.0, 3.0, -2.0, 1.0], -7.0, False, {}, FEATURES)


def stored() -> ConfidenceModel:
    return load_model(PATH, prior())


def confidence_features(inliers: int, static_count: int, inlier_rmse: float, icp_fitness: float | None,
                        icp_rmse: float | None, depth_coverage: float) -> np.ndarray:
    """(F,) float64 feature vector in FEATURES order.

    inliers / static_count: RANSAC inliers among the static correspondences; inlier_rmse:
    metres; icp_fitness in [0, 1] and icp_rmse metres (None when ICP did not run);
    depth_coverage: fraction of pixels with valid depth.
    """
    return np.array([
        math.log1p(max(inliers, 0)),
        inliers / static_count if static_count > 0 else 0.0,
        min(finite(inlier_rmse, 0.1), 0.1) / 0.05,
        finite(icp_fitness, 0.0),
        min(finite(icp_rmse, 0.05), 0.05) / 0.03,
        finite(depth_coverage, 0.0),
    ])


def pose_confidence(inliers: int, static_count: int, inlier_rmse: float, icp_fitness: float | None = None,
                    icp_rmse: float | None = None, depth_coverage: float = 1.0,
                    model: ConfidenceModel | None = None) -> float:
    """Confidence in [0, 1] of a pose; 0 when there is no inlier at all."""
    if inliers <= 0:
        return 0.0
    feats = confidence_features(inliers, static_count, inlier_rmse, icp_fitness, icp_rmse, depth_coverage)
    return float((model or stored()).predict(feats))


