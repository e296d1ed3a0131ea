"""Confidence in [0, 1] that a pose is right (within 5 cm and 5 degrees).

A logistic model over a handful of fit statistics of the solver and ICP. Its parameters are
fitted by `reloc eval --calibrate` on validation frames (label: pose within 5 cm, 5 deg) and
stored in `confidence.json` beside this file; the same command reports the area under the
ROC curve of correct-vs-confidence. Without that file a prior (monotone in the obvious
directions, not fitted) is used and `calibrated` says so.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

FEATURES = ("log_inliers", "inlier_ratio", "inlier_rmse", "icp_fitness", "icp_rmse", "depth_coverage")
DEFAULT_PATH = os.path.join(os.path.dirname(__file__), "confidence.json")
# The 'views' method's poses come from ICP alone: the same features, filled from the ICP fit
# (inliers = source points within the fit threshold), with their own fitted parameters.
VIEWS_PATH = os.path.join(os.path.dirname(__file__), "confidence_views.json")


@dataclass
class ConfidenceModel:
    """p = sigmoid(bias + weights . features); features in FEATURES order."""

    weights: list[float] = field(default_factory=lambda: [1.5, 2.0, -2.0, 3.0, -2.0, 1.0])
    bias: float = -7.0
    calibrated: bool = False
    meta: dict = field(default_factory=dict)

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(N, F) or (F,) features -> (N,) or scalar probabilities."""
        z = np.asarray(features, dtype=np.float64) @ np.asarray(self.weights) + self.bias
        return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))

    def to_json(self) -> dict:
        return {"features": list(FEATURES), "weights": list(map(float, self.weights)), "bias": float(self.bias),
                "calibrated": self.calibrated, "meta": self.meta}

    @classmethod
    def from_json(cls, data: dict) -> "ConfidenceModel":
        if list(data.get("features", [])) != list(FEATURES):
            raise ValueError(f"confidence parameters are for features {data.get('features')}, expected {FEATURES}")
        return cls(list(data["weights"]), float(data["bias"]), bool(data.get("calibrated", True)), data.get("meta", {}))


_cache: dict[str, ConfidenceModel] = {}


def load_model(path: str | None = None) -> ConfidenceModel:
    """The stored model at `path` (default: confidence.json beside this file), else the prior."""
    path = path or DEFAULT_PATH
    if path not in _cache:
        if os.path.exists(path):
            with open(path) as f:
                _cache[path] = ConfidenceModel.from_json(json.load(f))
        else:
            _cache[path] = ConfidenceModel()
    return _cache[path]


def save_model(model: ConfidenceModel, path: str | None = None) -> str:
    path = path or DEFAULT_PATH
    with open(path, "w") as f:
        json.dump(model.to_json(), f, indent=2)
        f.write("\n")
    _cache.pop(path, None)
    return path


def confidence_features(inliers: int, static_count: int, inlier_rmse: float, icp_fitness: float | None,
                        icp_rmse: float | None, depth_coverage: float) -> np.ndarray:
    """(F,) float64 feature vector in FEATURES order.

    inliers / static_count: RANSAC inliers among the static correspondences; inlier_rmse:
    metres; icp_fitness in [0, 1] and icp_rmse metres (None when ICP did not run);
    depth_coverage: fraction of pixels with valid depth.
    """
    def finite(x: float | None, fallback: float) -> float:
        return float(x) if x is not None and math.isfinite(x) else fallback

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
    return float((model or load_model()).predict(feats))


def fit_model(features: np.ndarray, labels: np.ndarray, l2: float = 1e-3, iterations: int = 50) -> ConfidenceModel:
    """Logistic regression by Newton's method (IRLS) with a small L2 penalty on the weights.

    features: (N, F); labels: (N,) bool (pose correct). Needs both classes present.
    """
    x = np.asarray(features, dtype=np.float64)
    y = np.asarray(labels, dtype=np.float64)
    if len(np.unique(y)) < 2:
        raise ValueError("calibration needs both correct and wrong poses among the frames")
    a = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    beta = np.zeros(a.shape[1])
    reg = l2 * len(x) * np.eye(a.shape[1])
    reg[-1, -1] = 0.0
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-np.clip(a @ beta, -50, 50)))
        grad = a.T @ (p - y) + reg @ beta
        hess = (a * (p * (1 - p))[:, None]).T @ a + reg + 1e-9 * np.eye(len(beta))
        step = np.linalg.solve(hess, grad)
        beta -= step
        if np.abs(step).max() < 1e-8:
            break
    return ConfidenceModel(list(beta[:-1]), float(beta[-1]), True)


def roc_auc(scores: Sequence[float], labels: Sequence[bool]) -> float:
    """Area under the ROC curve (probability that a random correct pose outranks a random
    wrong one; ties count half). nan when one class is missing."""
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(labels, dtype=bool)
    pos, neg = s[y], s[~y]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    order = np.argsort(np.concatenate([pos, neg]), kind="mergesort")
    ranks = np.empty(len(order))
    allv = np.concatenate([pos, neg])[order]
    # Average ranks over ties.
    i = 0
    r = np.arange(1, len(allv) + 1, dtype=np.float64)
    while i < len(allv):
        j = i
        while j + 1 < len(allv) and allv[j + 1] == allv[i]:
            j += 1
        r[i:j + 1] = (i + j + 2) / 2.0
        i = j + 1
    ranks[order] = r
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2.0) / (len(pos) * len(neg)))
