"""The confidence of 'colour': a logistic model of the answer's render-match statistics, fitted
on this method's own answers with `reloc eval --rgb-only --calibrate`.

Features: log(1 + inliers) of the final pose's match with the render at it; the share of that
match's cell pairs the pose explains; runner_up: the first-round inliers of the best hypothesis
that is another place, over the answer's own first-round inliers (0 when there is none);
photometric_residual: the robust mean absolute difference of normalised intensity between the
frame and the render at the answer after the photometric alignment (`UNALIGNED` when the
alignment took nothing: too little texture, or it slid too far)."""
from __future__ import annotations

import math
import os

from core.confidence import ConfidenceModel, load_model

FEATURES = ("log_inliers", "inlier_ratio", "runner_up", "photometric_residual")
UNALIGNED = 1.0
PATH = os.path.join(os.path.dirname(__file__), "confidence.json")


def prior() -> ConfidenceModel:
    """Monotone in the obvious directions, not fitted: many inliers that explain most matches,
    no other place nearly as good, and a frame that looks like the render at the answer."""
    return ConfidenceModel([2.0, 4.0, -4.0, -4.0], -9.0, False, {}, FEATURES)


def stored() -> ConfidenceModel:
    return load_model(PATH, prior())


def confidence_features(inliers: int, matches: int, runner_up: float, residual: float) -> list[float]:
    return [math.log1p(max(inliers, 0)), inliers / max(matches, 1), float(runner_up), float(residual)]
