"""The views method's confidence: a logistic model of the answer's fit.

The method has no correspondences: its features describe the ICP fit of the answer, how well
the frame's luminance agrees with the mesh colours there, and by how much the answer beat the
best candidate pose far from it (an ambiguous room has a small margin). A view of one or two
planes can fit the depth anywhere along them (constraint: the smallest over the largest
eigenvalue of the matched normals' scatter).
"""
from __future__ import annotations

import math
import os

import numpy as np

from core.confidence import ConfidenceModel, finite, load_model

FEATURES = ("icp_fitness", "icp_rmse", "photometric", "margin", "depth_coverage", "log_points", "constraint")
PATH = os.path.join(os.path.dirname(__file__), "confidence.json")

# When another place in the room (a verified candidate further than the separation) scores
# within this of the answer (`RetrieveOutcome.margin`, fit + colour), the frame fits both about
# as well: the answer is at best a coin toss between them, so its confidence is capped at
# AMBIGUOUS_CONFIDENCE and the reason says 'ambiguous'. The logistic model weighs the margin
# linearly and cannot express that cliff.
AMBIGUITY_MARGIN = 0.01
AMBIGUOUS_CONFIDENCE = 0.5

# An answer under which fewer than this share of the frame's points lie on the static mesh
# explains too little of the frame to be 'ok', whatever its colour agreement and constraint say
# (the logistic model adds them up, and a well-constrained, well-coloured view can outweigh a
# fit of a seventh of the frame): its confidence is capped at POOR_FIT_CONFIDENCE, the reason
# 'poor_fit'. Right answers of changed rooms keep well above it; moved furniture takes a share
# of the frame, not most of it.
MIN_OK_FITNESS = 0.4
POOR_FIT_CONFIDENCE = 0.5

# An answer whose matched surfaces leave it free to slide or turn (one plane, two planes, a
# plane and a little clutter: the smallest eigenvalue of the matched normals' scatter below
# this share of the largest) is pinned down by colour alone; a wall, a floor or a ceiling of
# one colour fits a frame of it in many places, so such an answer is at best 'limited' (its
# confidence capped at UNDERCONSTRAINED_CONFIDENCE, the reason 'underconstrained'). Views of
# furnished rooms from a standing height keep well above it; cameras close to a wall, the
# floor or the ceiling fall below. A local search near a prior is not capped: the prior's
# radius bounds where such an answer can slide, and a tracker's next frame sees more.
MIN_OK_CONSTRAINT = 0.015
UNDERCONSTRAINED_CONFIDENCE = 0.5


def prior() -> ConfidenceModel:
    return ConfidenceModel([6.0, -2.0, 3.0, 4.0, 0.5, 0.3, 3.0], -7.0, False, {}, FEATURES)


def stored() -> ConfidenceModel:
    return load_model(PATH, prior())


def view_confidence_features(fitness: float, rmse: float, photometric: float, margin: float, depth_coverage: float,
                             points: int, constraint: float = 0.0) -> np.ndarray:
    """(F,) float64 in FEATURES order: ICP fitness in [0, 1] and rmse (metres) of the
    answer, luminance correlation in [-1, 1], score margin over the best distant candidate
    (clipped to [0, 1]), fraction of pixels with depth, number of source points, normal-scatter
    eigenvalue ratio in [0, 1] (x 3: it rarely exceeds 1/3)."""
    return np.array([finite(fitness, 0.0), min(finite(rmse, 0.05), 0.05) / 0.03, finite(photometric, 0.0),
                     float(np.clip(finite(margin, 0.0), 0.0, 1.0)), finite(depth_coverage, 0.0),
                     math.log1p(max(points, 0)) / 7.0, 3.0 * float(np.clip(finite(constraint, 0.0), 0.0, 1.0))])


