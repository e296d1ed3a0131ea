"""Confidence in [0, 1] that a pose is right (within 5 cm and 5 degrees): a logistic model.

Each method describes its answers by a few fit statistics (its feature set) and keeps the
fitted parameters in a JSON file beside its code; `reloc eval --calibrate` fits them on
validation frames and reports the area under the ROC curve. Without that file the method's
prior (monotone in the obvious directions, not fitted) is used, and `calibrated` says so.
"""
from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

log = logging.getLogger(__name__)


@dataclass
class ConfidenceModel:
    """p = sigmoid(bias + weights . features), features in the order of `features`."""

    weights: list[float]
    bias: float
    calibrated: bool = False
    meta: dict[str, Any] = field(default_factory=dict)
    features: tuple[str, ...] = ()

    def predict(self, features: np.ndarray) -> npt.NDArray[np.float64] | np.float64:
        """(N, F) or (F,) features -> (N,) or scalar probabilities."""
        x = np.asarray(features, dtype=np.float64)
        z: npt.NDArray[np.float64] | np.float64 = x @ np.asarray(self.weights) + self.bias
        return 1.0 / (1.0 + np.exp(-np.clip(z, -50, 50)))

    def to_json(self) -> dict[str, Any]:
        return {"features": list(self.features), "weights": list(map(float, self.weights)), "bias": float(self.bias),
                "calibrated": self.calibrated, "meta": self.meta}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ConfidenceModel:
        names = tuple(data.get("features", []))
        weights = list(data["weights"])
        if not names or len(names) != len(weights):
            raise ValueError(f"confidence parameters name {len(names)} features for {len(weights)} weights")
        return cls(weights, float(data["bias"]), bool(data.get("calibrated", True)), data.get("meta", {}), names)


_cache: dict[str, ConfidenceModel] = {}


def load_model(path: str, prior: ConfidenceModel) -> ConfidenceModel:
    """The stored model at `path` when it is fitted for `prior`'s features, else `prior`."""
    if path not in _cache:
        model = prior
        if os.path.exists(path):
            with open(path) as f:
                data = json.load(f)
            if tuple(data.get("features", [])) == tuple(prior.features):
                model = ConfidenceModel.from_json(data)
            else:  # fitted for another feature set: refit with `reloc eval --calibrate`
                log.warning("confidence parameters in %s are for features %s, not %s; using the prior",
                            path, data.get("features"), list(prior.features))
        _cache[path] = model
    return _cache[path]


def save_model(model: ConfidenceModel, path: str) -> str:
    with open(path, "w") as f:
        json.dump(model.to_json(), f, indent=2)
        f.write("\n")
    _cache.pop(path, None)
    return path


def finite(x: float | None, fallback: float) -> float:
    """x as a float, or fallback when it is None or not finite."""
    return float(x) if x is not None and math.isfinite(x) else fallback


def fit_model(features: np.ndarray, labels: np.ndarray, names: tuple[str, ...], l2: float = 1e-3,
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


def precision_coverage_auc(scores: Sequence[float], labels: Sequence[bool]) -> float:
    """Area under the precision-against-coverage curve, as the map-free benchmark scores a
    confidence: frames ranked by score, highest first; at each coverage k / N the precision
    is the share of the k best-ranked frames that are right, and the area is its mean over
    k = 1..N. Frames of equal score count in random order (the expected precision). It is
    highest, for a given share of right frames, when every right frame outranks every wrong
    one, and that share when the score says nothing; nan without frames."""
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(labels, dtype=np.float64)
    if len(s) == 0:
        return float("nan")
    s = np.where(np.isfinite(s), s, -np.inf)
    order = np.argsort(-s, kind="mergesort")
    s, y = s[order], y[order]
    # tie groups: [start, end) of each run of equal scores
    starts = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
    ends = np.r_[starts[1:], len(s)]
    right_before = np.r_[0.0, np.cumsum(y)][starts]
    right_in = np.add.reduceat(y, starts)
    size = (ends - starts).astype(np.float64)
    k = np.arange(1, len(s) + 1, dtype=np.float64)
    group = np.repeat(np.arange(len(starts)), (ends - starts))
    within = k - starts[group]                      # 1..n inside each group
    expected_right = right_before[group] + within * right_in[group] / size[group]
    return float(np.mean(expected_right / k))
