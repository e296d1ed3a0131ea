"""The generic logistic confidence model (core.confidence); each method's features are tested
with the method (tests/methods/test_confidence.py)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from core import confidence as C

NAMES = ("a", "b")


def test_roc_auc_known_values():
    assert C.roc_auc([0.9, 0.8, 0.1, 0.2], [True, True, False, False]) == 1.0
    assert C.roc_auc([0.1, 0.2, 0.9, 0.8], [True, True, False, False]) == 0.0
    assert C.roc_auc([0.5, 0.5, 0.5, 0.5], [True, False, True, False]) == 0.5
    # one of the 2 x 2 pairs misordered
    assert C.roc_auc([0.9, 0.3, 0.4, 0.1], [True, True, False, False]) == pytest.approx(0.75)
    assert np.isnan(C.roc_auc([0.1, 0.2], [True, True]))


def test_precision_coverage_auc_known_values():
    # ranked right, right, wrong: precision 1, 1, 2/3 at the three coverages
    assert C.precision_coverage_auc([0.9, 0.8, 0.1], [True, True, False]) == pytest.approx(8 / 9)
    # the wrong frame first: 0, 1/2, 2/3
    assert C.precision_coverage_auc([0.1, 0.8, 0.9], [True, True, False]) == pytest.approx(7 / 18)
    # a score that says nothing: the share of right frames at every coverage
    assert C.precision_coverage_auc([0.5] * 4, [True, True, False, False]) == pytest.approx(0.5)
    # a tie in the middle counts at its expected precision: 1, 3/4, 2/3, 1/2
    assert C.precision_coverage_auc([0.9, 0.5, 0.5, 0.1], [True, False, True, False]) == pytest.approx(35 / 48)
    assert C.precision_coverage_auc([1.0, 1.0], [True, True]) == 1.0
    assert np.isnan(C.precision_coverage_auc([], []))


def test_predict_is_a_bounded_sigmoid():
    model = C.ConfidenceModel([1.0, -1.0], 0.0, False, {}, NAMES)
    assert float(model.predict(np.zeros(2))) == pytest.approx(0.5)
    p = model.predict(np.array([[1e6, 0.0], [0.0, 1e6], [1.0, 0.0]]))
    assert p.shape == (3,) and np.all((p >= 0) & (p <= 1)) and p[0] > p[2] > 0.5 > p[1]


def test_finite():
    assert C.finite(None, 2.0) == 2.0 and C.finite(float("nan"), 3.0) == 3.0 and C.finite(1.5, 0.0) == 1.5


def test_fit_separates_and_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    n = 400
    good = rng.random(n) < 0.5
    x = np.stack([np.where(good, rng.uniform(0.7, 1.0, n), rng.uniform(0.0, 0.6, n)), rng.normal(size=n)], axis=1)
    model = C.fit_model(x, good, NAMES)
    assert model.calibrated and model.features == NAMES
    assert C.roc_auc(model.predict(x), good) > 0.95
    path = C.save_model(model, str(tmp_path / "c.json"))
    data = json.loads(open(path).read())
    assert data["features"] == list(NAMES) and data["calibrated"] is True
    back = C.load_model(path, C.ConfidenceModel([0.0, 0.0], 0.0, False, {}, NAMES))
    assert back.calibrated
    np.testing.assert_allclose(back.predict(x), model.predict(x))


def test_fit_needs_both_classes():
    with pytest.raises(ValueError):
        C.fit_model(np.zeros((5, 2)), np.ones(5, bool), NAMES)


def test_wrong_feature_list_is_rejected():
    with pytest.raises(ValueError):
        C.ConfidenceModel.from_json({"features": ["a", "b"], "weights": [1.0], "bias": 0.0})
    with pytest.raises(ValueError):
        C.ConfidenceModel.from_json({"weights": [1.0], "bias": 0.0})


def test_missing_file_is_the_prior(tmp_path):
    prior = C.ConfidenceModel([1.0, 1.0], -1.0, False, {}, NAMES)
    assert C.load_model(str(tmp_path / "absent.json"), prior) is prior


def test_stale_parameter_file_falls_back_to_the_prior(tmp_path, caplog):
    """Parameters fitted for another feature list must not break localisation: the prior of
    the current features is used, with a warning."""
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"features": ["icp_fitness", "icp_rmse"], "weights": [1.0, 2.0], "bias": 0.0}))
    prior = C.ConfidenceModel([1.0, 1.0], -1.0, False, {}, NAMES)
    with caplog.at_level("WARNING"):
        model = C.load_model(str(path), prior)
    assert model is prior and model.calibrated is False
    assert "using the prior" in caplog.text
