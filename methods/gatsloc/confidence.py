"""The confidence of 'gatsloc': a logistic model of its RANSAC and ICP statistics (the paper
method's features, fitted on this method's own answers with `reloc eval --calibrate`)."""
from __future__ import annotations

import os

from core.confidence import ConfidenceModel, load_model
from methods.paper import confidence as paper_confidence
from methods.paper.confidence import FEATURES, confidence_features

__all__ = ["FEATURES", "confidence_features", "pose_confidence", "stored", "PATH"]

PATH = os.path.join(os.path.dirname(__file__), "confidence.json")


def stored() -> ConfidenceModel:
    return load_model(PATH, paper_confidence.prior())


def pose_confidence(inliers: int, static_count: int, inlier_rmse: float, icp_fitness: float | None = None,
                    icp_rmse: float | None = None, depth_coverage: float = 1.0) -> float:
    return paper_confidence.pose_confidence(inliers, static_count, inlier_rmse, icp_fitness, icp_rmse,
                                            depth_coverage, stored())
