"""Spearman's rho and p (studies/correlation.py) against scipy.stats.spearmanr (the reference)."""

import warnings

import numpy as np
import pytest
import scipy.stats

from eco_jax.studies.correlation import spearman


def _scipy(x, y):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ConstantInputWarning, n = 2 RuntimeWarning
        res = scipy.stats.spearmanr(x, y)
    return float(res.statistic), float(res.pvalue)


def _close(a, b, tol=1e-12):
    if np.isnan(b):
        return np.isnan(a)
    return abs(a - b) <= tol * max(1.0, abs(b))


@pytest.mark.parametrize("n", [3, 4, 6, 7, 20, 200])
@pytest.mark.parametrize("ties", [False, True])
def test_matches_scipy(n, ties):
    rng = np.random.default_rng(n + 1000 * ties)
    for _ in range(10):
        if ties:  # few distinct values on both sides: many ties
            x = rng.integers(0, 3, n).astype(float)
            y = rng.integers(0, 4, n) + 0.5 * x
        else:
            x = rng.normal(size=n)
            y = rng.normal() * x + rng.normal(size=n)
        rho, p = spearman(x, y)
        ref_rho, ref_p = _scipy(x, y)
        assert _close(rho, ref_rho) and _close(p, ref_p), (x, y, rho, p, ref_rho, ref_p)


@pytest.mark.parametrize(
    "x, y",
    [
        ([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], [1.0, 4.0, 9.0, 16.0, 25.0, 36.0]),  # monotone: 1, p 0
        ([1.0, 2.0, 3.0, 4.0], [8.0, 4.0, 2.0, 1.0]),  # anti-monotone: -1
        ([1, 2, 2, 3, 3, 3], [3, 1, 2, 2, 5, 4]),  # ints with ties on both sides
        ([1.0, 2.0, 3.0], [3.0, 1.0, 2.0]),  # n = 3
        ([1.0, 2.0], [2.0, 1.0]),  # n = 2: rho -1, p NaN
        ([1.0, 2.0, 3.0], [1.0, 1.0, 1.0]),  # constant side: NaN
        ([1.0, 2.0, np.nan, 4.0], [1.0, 2.0, 3.0, 4.0]),  # NaN propagates
    ],
)
def test_edge_cases_match_scipy(x, y):
    rho, p = spearman(x, y)
    ref_rho, ref_p = _scipy(x, y)
    assert _close(rho, ref_rho) and _close(p, ref_p), (rho, p, ref_rho, ref_p)


def test_hand_computed():
    # ranks of y = (1, 3, 2, 5, 4, 6): d = (0, 1, -1, 1, -1, 0), rho = 1 - 6 * 4 / (6 * 35)
    rho, p = spearman(np.arange(6.0), [1.0, 3.0, 2.0, 5.0, 4.0, 6.0])
    assert rho == pytest.approx(1.0 - 24.0 / 210.0, abs=1e-15)
    assert 0.0 < p < 0.05


@pytest.mark.parametrize(
    "x", [np.array([1, None, 3], dtype=object), np.array(["a", "b", "c"]), np.ones(3, complex)]
)
def test_non_numeric_input_raises(x):
    with pytest.raises(ValueError, match="^x must be a real numeric array"):
        spearman(x, [1.0, 2.0, 3.0])


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="same length"):
        spearman([1.0, 2.0, 3.0], [1.0, 2.0])
