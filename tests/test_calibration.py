"""The fit of the biofidelic set's open points: identifiability figures and residual weighting
(vertebra_model.calibration; docs/vertebra_model.md, "The biofidelic set")."""

import math

import numpy as np
import pytest

from vertebra_model.calibration import FITTED, FORCE_SIGMA_LOG, fit_residuals, identifiability


def test_identifiability_of_orthogonal_and_of_collinear_parameters():
    ranges = np.array([b - a for (a, b), _, _ in FITTED.values()])
    J = np.array([[2.0, 0.0], [0.0, 0.5], [0.0, 0.0]]) / ranges      # range-scaled: diag(2, 0.5)
    r = np.array([0.1, -0.2, 0.3])
    out = identifiability(J, r)
    assert np.allclose(out["correlation"], np.eye(2), atol=1e-12)
    assert out["condition_number"] == pytest.approx(4.0)
    assert np.allclose(out["normalised_sensitivity"], [[2.0, 0.0], [0.0, 0.5], [0.0, 0.0]])
    s = math.sqrt(float(r @ r) / (3 - 2))
    assert out["standard_error"] == pytest.approx([s * ranges[0] / 2.0, s * ranges[1] / 0.5])
    collinear = identifiability(np.array([[1.0, 2.0], [2.0, 4.0], [0.5, 1.0]]), r)
    assert abs(collinear["correlation"][0][1]) == pytest.approx(1.0, abs=1e-6)
    assert collinear["condition_number"] > 1e12
    assert identifiability(np.array([[1.0, 0.0], [2.0, 0.0]]), r[:2])["unidentified"] == [list(FITTED)[1]]


def test_fit_residuals_weight_moment_and_force_cases():
    result = {"cases": [{"name": "FLX", "z": -0.5}, {"name": "AS", "z": None, "ratio": math.e}]}
    assert fit_residuals(result, ("FLX", "AS")) == pytest.approx([-0.5, 1.0 / FORCE_SIGMA_LOG])
