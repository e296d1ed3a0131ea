"""Each method's confidence features and its prior (methods.paper.confidence,
methods.views.confidence) over the generic model of core.confidence."""
from __future__ import annotations

import json

import numpy as np
import pytest

from core import confidence as C
from methods.paper import confidence as P
from methods.views import confidence as V


def test_paper_features_shape_and_missing_icp():
    f = P.confidence_features(100, 400, 0.02, None, None, 0.9)
    assert f.shape == (len(P.FEATURES),) and np.all(np.isfinite(f))
    assert f[1] == pytest.approx(0.25) and f[3] == 0.0
    assert np.all(np.isfinite(P.confidence_features(0, 0, float("nan"), float("nan"), float("nan"), 0.0)))


def test_paper_prior_is_monotone_and_bounded():
    lo = P.pose_confidence(8, 400, 0.04, 0.3, 0.02, 0.9, model=P.prior())
    hi = P.pose_confidence(300, 400, 0.01, 0.95, 0.008, 0.9, model=P.prior())
    assert 0.0 <= lo < hi <= 1.0
    assert P.pose_confidence(0, 400, 0.01, 0.9, 0.01, 0.9) == 0.0


def test_paper_fit_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    n = 400
    good = rng.random(n) < 0.5
    inliers = np.where(good, rng.integers(100, 400, n), rng.integers(5, 60, n))
    fitness = np.where(good, rng.uniform(0.7, 1.0, n), rng.uniform(0.0, 0.6, n))
    x = np.stack([P.confidence_features(int(i), 500, 0.02, float(f), 0.01, 0.9)
                  for i, f in zip(inliers, fitness, strict=True)])
    model = C.fit_model(x, good, P.FEATURES)
    assert C.roc_auc(model.predict(x), good) > 0.95
    path = C.save_model(model, str(tmp_path / "c.json"))
    assert json.loads(open(path).read())["features"] == list(P.FEATURES)
    back = C.load_model(path, P.prior())
    np.testing.assert_allclose(back.predict(x), model.predict(x))


def test_stored_models_are_for_the_current_features():
    assert P.stored().features == P.FEATURES
    assert V.stored().features == V.FEATURES


def test_views_prior_on_a_stale_file(tmp_path, caplog):
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"features": ["icp_fitness", "icp_rmse"], "weights": [1.0, 2.0], "bias": 0.0}))
    with caplog.at_level("WARNING"):
        model = C.load_model(str(path), V.prior())
    assert model.features == V.FEATURES and model.calibrated is False
    assert "using the prior" in caplog.text
    x = V.view_confidence_features(0.9, 0.01, 0.6, 0.5, 0.9, 800, 0.2)
    assert x.shape == (len(V.FEATURES),) and 0.0 < float(model.predict(x)) < 1.0
    assert np.all(np.isfinite(V.view_confidence_features(float("nan"), float("nan"), float("nan"), float("nan"),
                                                         0.0, 0, float("nan"))))
