"""Transfer confidence: features, fit, scores and the reliability table."""

from __future__ import annotations

import numpy as np
import pytest

from segxfer.confidence import (
    DEFAULT,
    FEATURES,
    ConfidenceModel,
    calibration,
    feature_matrix,
    works,
)
from segxfer.errors import ParameterError


def _features(n, rng):
    return feature_matrix(
        rng.uniform(0.3, 1.0, n),
        rng.uniform(0, 2, n),
        rng.uniform(0.5, 2, n),
        rng.uniform(0, 1.2, n),
        rng.random(n) < 0.2,
        rng.random(n) < 0.3,
    )


def test_feature_matrix_columns_and_checks():
    x = feature_matrix([0.9], [0.1], [0.5], [0.2], [True], [False])
    assert x.shape == (1, len(FEATURES))
    np.testing.assert_allclose(x[0], [0.9, 0.1, np.log(2.0), 0.2, 1.0, 0.0])
    with pytest.raises(ParameterError, match="length"):
        feature_matrix([0.9, 0.8], [0.1], [1.0], [0.2], [True], [False])
    with pytest.raises(ParameterError, match="finite"):
        feature_matrix([np.nan], [0.1], [1.0], [0.2], [True], [False])
    with pytest.raises(ParameterError, match="positive"):
        feature_matrix([0.9], [0.1], [0.0], [0.2], [True], [False])


def test_works_needs_closure_and_half_the_source_robustness():
    got = works([True, True, False, True], [0.5, 0.2, 0.9, 0.0], [0.8, 0.8, 0.1, 0.0])
    assert got.tolist() == [True, False, False, True]


def test_fit_learns_which_way_a_feature_points_and_scores_are_calibrated():
    rng = np.random.default_rng(0)
    x = _features(4000, rng)
    # Works when the contact cone angle is small (the truth here), with label noise.
    p = 1.0 / (1.0 + np.exp(8.0 * (x[:, 3] - 0.5)))
    y = rng.random(len(p)) < p
    model = ConfidenceModel.fit(x, y)
    assert model.coef[FEATURES.index("cone_angle")] < -1.0
    assert (
        max(abs(model.coef[i]) for i in range(len(FEATURES)) if FEATURES[i] != "cone_angle") < 0.3
    )
    test = _features(4000, np.random.default_rng(1))
    s = model.score(test)
    assert ((s > 0) & (s < 1)).all()
    truth = 1.0 / (1.0 + np.exp(8.0 * (test[:, 3] - 0.5)))
    assert np.abs(s - truth).mean() < 0.05
    table = calibration(s, np.random.default_rng(2).random(len(truth)) < truth, bins=5)
    assert sum(b["n"] for b in table) == len(s)
    for b in table:
        if b["n"] > 200:
            assert abs(b["mean_score"] - b["worked"]) < 0.06


def test_model_checks_and_the_shipped_default_scores():
    with pytest.raises(ParameterError, match="coef"):
        ConfidenceModel(coef=(1.0,), intercept=0.0, mean=(0.0,) * 6, scale=(1.0,) * 6)
    with pytest.raises(ParameterError, match="scale"):
        ConfidenceModel(coef=(0.0,) * 6, intercept=0.0, mean=(0.0,) * 6, scale=(0.0,) * 6)
    with pytest.raises(ParameterError, match="worked"):
        ConfidenceModel.fit(np.zeros((3, 6)), np.ones(3, dtype=bool))
    good = feature_matrix([0.95], [0.05], [1.0], [0.05], [False], [False])
    bad = feature_matrix([0.3], [3.0], [3.0], [1.3], [True], [True])
    # The shipped fit: a well-fitting transfer scores above a poorly fitting one, and
    # a steeper contact angle lowers the score.
    assert DEFAULT.score(good)[0] > DEFAULT.score(bad)[0]
    assert DEFAULT.coef[FEATURES.index("cone_angle")] < 0 and 0 < DEFAULT.threshold <= 1
