"""Confidence in [0, 1] that a pose is right (within 5 cm and 5 degrees).

A logistic model over a handful of fit statistics of the solver and ICP. Its parameters are
fitted by `reloc eval --calibrate` on validation frames (label: pose within 5 cm, 5 deg) and
stored in `confidence.json` beside this file; the same command reports the area under the
ROC curve of correct-vs-confidence. Without that file a prior (monotone in the obvious
directions, not fitted) is used and `calibrated` says so.
"""
from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

log = logging.getLogger(__name__)

FEATURES = ("log_inliers", "inlier_ratio", "inlier_rmse", "icp_fitness", "icp_rmse", "depth_coverage")
# The 'views' method has no correspondences: its features describe the ICP fit of the answer,
# how well the frame's luminance agrees with the mesh colours there, and by how much the
# answer beat the best candidate pose far from it (an ambiguous room has a small margin).
# A view of one or two planes can fit the depth anywhere along them (constraint: the smallest
# over the largest eigenvalue of the matched normals' scatter). Tried and dropped: the share of
# candidates ending on the answer (2-fold AUC 0.886 without it, 0.885 with it, on data/calib).
VIEW_FEATURES = ("icp_fitness", "icp_rmse", "photometric", "margin", "depth_coverage", "log_points", "constraint")
# Below it a pose is 'limited' (RELOC_CONFIDENCE_THRESHOLD). Chosen on the out-of-fold
# confidences of data/calib48 (`reloc eval --calibrate` prints the table): at 0.8, 58 % of the
# wrong answers and 74 % of those off by more than 0.5 m are flagged, and 4.7 % of the right
# ones; 96.7 % of the 'ok' answers are right (93.8 % at 0.5).
DEFAULT_THRESHOLD = 0.8

# When another place in the room (a verified candidate further than the separation) scores
# within this of the answer (`RetrieveOutcome.margin`, fit + colour), the frame fits both about
# as well: the answer is at best a coin toss between them, so its confidence is capped at
# AMBIGUOUS_CONFIDENCE and the reason says 'ambiguous'. The logistic confidence weighs the
# margin linearly and kept such answers above the threshold: on calib48's 1,440 validation
# frames (session 7, 32 candidate views) 3 of the 5 answers off by metres (half-turned twins of
# near-symmetric rooms) that were 'ok' had a margin below 0.01, against 2 of 1,387 right
# answers (none of the held-out rooms' or the kitchen's right answers).
AMBIGUITY_MARGIN = 0.01
AMBIGUOUS_CONFIDENCE = 0.5

DEFAULT_PATH = os.path.join(os.path.dirname(__file__), "confidence.json")
# The fitted parameters of the 'views' method (VIEW_FEATURES).
VIEWS_PATH = os.path.join(os.path.dirname(__file__), "confidence_views.json")


@dataclass
class ConfidenceModel:
    """p = sigmoid(bias + weights . features), features in the order of `features` (FEATURES
    or VIEW_FEATURES)."""

    weights: list[float] = field(default_factory=lambda: [1.5, 2.0, -2.0, 3.0, -2.0, 1.0])
    bias: float = -7.0
    calibrated: bool = False
    meta: dict = field(default_factory=dict)
    features: tuple[str, ...] = FEATURES

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(N, F) or (F,) features -> (N,) or scalar probabilities."""
        z = np.asarray(features, dtype=np.float64) @ np.asarray(self.weights) + self.bias
        return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))

    def to_json(self) -> dict:
        return {"features": list(self.features), "weights": list(map(float, self.weights)), "bias": float(self.bias),
                "calibrated": self.calibrated, "meta": self.meta}

    @classmethod
    def from_json(cls, data: dict) -> "ConfidenceModel":
        names = tuple(data.get("features", []))
        if names not in (FEATURES, VIEW_FEATURES):
            raise ValueError(f"confidence parameters are for features {list(names)}, expected {FEATURES} or "
                             f"{VIEW_FEATURES}")
        return cls(list(data["weights"]), float(data["bias"]), bool(data.get("calibrated", True)), data.get("meta", {}),
                   names)


def prior(features: tuple[str, ...] = FEATURES) -> ConfidenceModel:
    """The unfitted model of a feature set (monotone in the obvious directions)."""
    if tuple(features) == VIEW_FEATURES:
        return ConfidenceModel([6.0, -2.0, 3.0, 4.0, 0.5, 0.3, 3.0], -7.0, False, {}, VIEW_FEATURES)
    return ConfidenceModel()


_cache: dict[str, ConfidenceModel] = {}


def load_model(path: str | None = None, features: tuple[str, ...] = FEATURES) -> ConfidenceModel:
    """The stored model at `path` (default: confidence.json beside this file), else the prior
    of `features`."""
    path = path or DEFAULT_PATH
    if path not in _cache:
        model = prior(features)
        if os.path.exists(path):
            with open(path) as f:
                data = json.load(f)
            if tuple(data.get("features", [])) == tuple(features):
                model = ConfidenceModel.from_json(data)
            else:  # fitted for another feature set: refit with `reloc eval --calibrate`
                log.warning("confidence parameters in %s are for features %s, not %s; using the prior",
                            path, data.get("features"), list(features))
        _cache[path] = model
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


def view_confidence_features(fitness: float, rmse: float, photometric: float, margin: float, depth_coverage: float,
                             points: int, constraint: float = 0.0) -> np.ndarray:
    """(F,) float64 in VIEW_FEATURES order: ICP fitness in [0, 1] and rmse (metres) of the
    answer, luminance correlation in [-1, 1], score margin over the best distant candidate
    (clipped to [0, 1]), fraction of pixels with depth, number of source points, normal-scatter
    eigenvalue ratio in [0, 1] (x 3: it rarely exceeds 1/3)."""
    def finite(x: float | None, fallback: float) -> float:
        return float(x) if x is not None and math.isfinite(x) else fallback

    return np.array([finite(fitness, 0.0), min(finite(rmse, 0.05), 0.05) / 0.03, finite(photometric, 0.0),
                     float(np.clip(finite(margin, 0.0), 0.0, 1.0)), finite(depth_coverage, 0.0),
                     math.log1p(max(points, 0)) / 7.0, 3.0 * float(np.clip(finite(constraint, 0.0), 0.0, 1.0))])


def pose_confidence(inliers: int, static_count: int, inlier_rmse: float, icp_fitness: float | None = None,
                    icp_rmse: float | None = None, depth_coverage: float = 1.0,
                    model: ConfidenceModel | None = None) -> float:
    """Confidence in [0, 1] of a pose; 0 when there is no inlier at all."""
    if inliers <= 0:
        return 0.0
    feats = confidence_features(inliers, static_count, inlier_rmse, icp_fitness, icp_rmse, depth_coverage)
    return float((model or load_model()).predict(feats))


def fit_model(features: np.ndarray, labels: np.ndarray, names: tuple[str, ...] = FEATURES, l2: float = 1e-3,
              iterations: int = 50) -> ConfidenceModel:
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
    return ConfidenceModel(list(beta[:-1]), float(beta[-1]), True, {}, tuple(names))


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
