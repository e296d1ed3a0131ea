from __future__ import annotations

import json

import numpy as np
import pytest

from core import confidence as C


def test_roc_auc_known_values():
    assert C.roc_auc([0.9, 0.8, 0.1, 0.2], [True, True, False, False]) == 1.0
    assert C.roc_auc([0.1, 0.2, 0.9, 0.8], [True, True, False, False]) == 0.0
    assert C.roc_auc([0.5, 0.5, 0.5, 0.5], [True, False, True, False]) == 0.5
    # one of the 2 x 2 pairs misordered
    assert C.roc_auc([0.9, 0.3, 0.4, 0.1], [True, True, False, False]) == pytest.approx(0.75)
    assert np.isnan(C.roc_auc([0.1, 0.2], [True, True]))


def test_features_shape_and_missing_icp():
    f = C.confidence_features(100, 400, 0.02, None, None, 0.9)
    assert f.shape == (len(C.FEATURES),) and np.all(np.isfinite(f))
    assert f[1] == pytest.approx(0.25) and f[3] == 0.0
    assert np.all(np.isfinite(C.confidence_features(0, 0, float("nan"), float("nan"), float("nan"), 0.0)))


def test_prior_is_monotone_and_bounded():
    lo = C.pose_confidence(8, 400, 0.04, 0.3, 0.02, 0.9, model=C.ConfidenceModel())
    hi = C.pose_confidence(300, 400, 0.01, 0.95, 0.008, 0.9, model=C.ConfidenceModel())
    assert 0.0 <= lo < hi <= 1.0
    assert C.pose_confidence(0, 400, 0.01, 0.9, 0.01, 0.9) == 0.0


def test_fit_separates_and_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    n = 400
    good = rng.random(n) < 0.5
    inliers = np.where(good, rng.integers(100, 400, n), rng.integers(5, 60, n))
    fitness = np.where(good, rng.uniform(0.7, 1.0, n), rng.uniform(0.0, 0.6, n))
    x = np.stack([C.confidence_features(int(i), 500, 0.02, float(f), 0.01, 0.9) for i, f in zip(inliers, fitness)])
    model = C.fit_model(x, good)
    assert C.roc_auc(model.predict(x), good) > 0.95
    path = C.save_model(model, str(tmp_path / "c.json"))
    data = json.loads(open(path).read())
    assert data["features"] == list(C.FEATURES) and data["calibrated"] is True
    back = C.load_model(path)
    np.testing.assert_allclose(back.predict(x), model.predict(x))


def test_fit_needs_both_classes():
    with pytest.raises(ValueError):
        C.fit_model(np.zeros((5, len(C.FEATURES))), np.ones(5, bool))


def test_wrong_feature_list_is_rejected():
    with pytest.raises(ValueError):
        C.ConfidenceModel.from_json({"features": ["a"], "weights": [1.0], "bias": 0.0})


def test_stale_parameter_file_falls_back_to_the_prior(tmp_path, caplog):
    """Parameters fitted for an older feature list must not break localisation: the prior of
    the current features is used, with a warning."""
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"features": ["icp_fitness", "icp_rmse"], "weights": [1.0, 2.0], "bias": 0.0}))
    with caplog.at_level("WARNING"):
        model = C.load_model(str(path), C.VIEW_FEATURES)
    assert model.features == C.VIEW_FEATURES and model.calibrated is False
    assert "using the prior" in caplog.text
    x = C.view_confidence_features(0.9, 0.01, 0.6, 0.5, 0.9, 800, 0.2)
    assert x.shape == (len(C.VIEW_FEATURES),) and 0.0 < float(model.predict(x)) < 1.0
