"""Tests for metrics.openloop: ADE / FDE and paired dADE / dFDE against numpy."""

import jax
import numpy as np
import pytest

from eco_jax import metrics
from eco_jax.metrics import ade, delta_ade, delta_fde, displacement, fde

from .helpers import not_real, not_real_params, random_walk


def test_hand_computed():
    gt = np.zeros((4, 2))
    pred = np.array([[3.0, 4.0], [0.0, 0.0], [0.0, 1.0], [6.0, 8.0]])  # errors 5, 0, 1, 10
    np.testing.assert_allclose(ade(pred, gt), 4.0)
    np.testing.assert_allclose(fde(pred, gt), 10.0)
    np.testing.assert_allclose(delta_ade(gt, pred, gt), -4.0)  # the refined plan is gt itself
    np.testing.assert_allclose(delta_fde(pred, pred, gt), 0.0)


def test_matches_numpy_and_ignores_headings():
    rng = np.random.default_rng(0)
    gt = np.stack([random_walk(6, seed=s) for s in range(10)])
    raw = gt + rng.normal(0, 0.7, gt.shape)
    ref = raw + rng.normal(0, 0.3, gt.shape)
    e_raw = np.linalg.norm(raw[..., :2] - gt[..., :2], axis=-1)
    e_ref = np.linalg.norm(ref[..., :2] - gt[..., :2], axis=-1)
    f = jax.jit(lambda r, x, g: (ade(x, g), fde(x, g), delta_ade(r, x, g), delta_fde(r, x, g)))
    a, fd, da, dfd = f(ref, raw, gt)
    np.testing.assert_allclose(a, e_raw.mean(-1), rtol=1e-6)
    np.testing.assert_allclose(fd, e_raw[:, -1], rtol=1e-6)
    np.testing.assert_allclose(da, e_ref.mean(-1) - e_raw.mean(-1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(dfd, e_ref[:, -1] - e_raw[:, -1], rtol=1e-5, atol=1e-6)
    spun = raw.copy()
    spun[..., 2] += 1.0
    np.testing.assert_allclose(ade(spun, gt), a, rtol=1e-6)
    np.testing.assert_allclose(ade(raw[..., :2], gt), a, rtol=1e-6)  # (N, 2) vs (N, 3)


def test_broadcast_samples_against_one_truth():
    rng = np.random.default_rng(1)
    gt = np.stack([random_walk(6, seed=s) for s in range(3)])  # (W, N, 3)
    samples = gt[:, None] + rng.normal(0, 0.5, (3, 5, 6, 3))  # (W, S, N, 3)
    got = ade(samples, gt[:, None])
    assert got.shape == (3, 5)
    ref = np.linalg.norm(samples[..., :2] - gt[:, None, :, :2], axis=-1).mean(-1)
    np.testing.assert_allclose(got, ref, rtol=1e-6)
    assert displacement(samples, gt[:, None]).shape == (3, 5, 6)


def test_gradient_finite_at_zero_error():
    gt = random_walk(6)
    g = jax.grad(lambda p: ade(p, gt))(gt)
    assert np.isfinite(np.asarray(g)).all()


def test_summary_pairs_before_and_after():
    from eco_jax.metrics import deficit, hugsim_comfort, summary, violations

    rng = np.random.default_rng(2)
    gt = np.stack([random_walk(6, seed=s, jitter=0.1) for s in range(8)])
    raw = gt + rng.normal(0, 0.8, gt.shape)
    hist = np.broadcast_to(np.array([[-6.0, 0.0, 0.0], [-3.0, 0.0, 0.0]]), (8, 2, 3))
    mask = np.ones((8, 2), bool)
    s = summary(raw, gt, hist, mask, gt, 0.5)
    e = np.linalg.norm(raw[..., :2] - gt[..., :2], axis=-1)
    np.testing.assert_allclose(s["dade"], -e.mean(), rtol=1e-5)
    np.testing.assert_allclose(s["dfde"], -e[:, -1].mean(), rtol=1e-5)
    assert s["ade_after"] == 0.0 and s["plans"] == 8
    np.testing.assert_allclose(s["deficit_before"], np.mean(deficit(raw, hist, mask, 0.5)))
    np.testing.assert_allclose(s["deficit_after"], np.mean(deficit(gt, hist, mask, 0.5)))
    np.testing.assert_allclose(s["com_before"], np.mean(hugsim_comfort(raw)))
    v = np.asarray(violations(raw, hist, mask, 0.5).any)
    np.testing.assert_allclose(s["profile_before"], v.mean(axis=0))
    assert s["deficit_before"] > s["deficit_after"]


# not a real numeric array (eco_jax issue 15): ValueError naming the argument
_GT = np.cumsum(np.full((6, 2), 1.0), axis=0)


@pytest.mark.parametrize(
    "name,value", not_real_params(pred=not_real(_GT), gt=not_real(_GT), scalars=())
)
def test_not_a_real_numeric_array_raises_naming_the_argument(name, value):
    args = {"pred": _GT + 0.5, "gt": _GT, name: value}
    for fn in (displacement, ade, fde):
        with pytest.raises(ValueError, match=rf"^{name} must be a real numeric"):
            fn(args["pred"], args["gt"])


@pytest.mark.parametrize(
    "name,value", not_real_params(refined=not_real(_GT), raw=not_real(_GT), scalars=())
)
def test_paired_changes_name_their_argument(name, value):
    args = {"refined": _GT + 0.5, "raw": _GT + 1.0, name: value}
    for fn in (delta_ade, delta_fde):
        with pytest.raises(ValueError, match=rf"^{name} must be a real numeric"):
            fn(args["refined"], args["raw"], _GT)


@pytest.mark.parametrize(
    "name,value",
    not_real_params(raw=not_real(_GT), refined=not_real(_GT), future=not_real(_GT), scalars=()),
)
def test_summary_names_its_argument(name, value):
    args = {"raw": _GT + 1.0, "refined": _GT + 0.5, "future": _GT, name: value}
    with pytest.raises(ValueError, match=rf"^{name} must be a real numeric"):
        metrics.summary(args["raw"], args["refined"], None, None, args["future"], 0.5)
