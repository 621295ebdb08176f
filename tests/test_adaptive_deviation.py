"""RefineConfig(deviation="adaptive"): w_d per plan from the plan's own roughness.

References: the roughness and the weight rule recomputed in numpy from their definition
(cost's module docstring), the scipy L-BFGS-B reference objective (tests/reference.py) solved
with those weights, real-log plans (recorded futures, emulated policy noise, i.i.d. noise).
"""

import numpy as np
import pytest

import eco_jax as eco
from eco_jax import cost
from eco_jax.boundary import make_problem

from .helpers import real_plans
from .reference import scipy_refine_fast, wrap


def numpy_roughness(plan, history, mask):
    """S(z0) / #triples with z0 = (existing history, h_0, plan), headings wrapped, numpy."""
    z = [None if not m else np.asarray(h, float) for h, m in zip(history, mask)]
    z += [np.zeros(3)] + [np.asarray(p, float) for p in plan]
    total, count = 0.0, 0
    for i in range(len(z) - 2):
        if z[i] is None or z[i + 1] is None or z[i + 2] is None:
            continue
        r = z[i + 2] - 2 * z[i + 1] + z[i]
        th = wrap(wrap(z[i + 2][2] - z[i + 1][2]) - wrap(z[i + 1][2] - z[i][2]))
        total += r[0] ** 2 + r[1] ** 2 + th**2
        count += 1
    return total / count


def numpy_weight(rough, w_s=3.0, w_d=0.05):
    excess = max(rough - cost.ROUGHNESS_FLOOR, 1e-12)
    return float(np.clip(w_s * cost.ADAPTIVE_GAIN / excess, w_d, cost.ADAPTIVE_CAP * w_s))


@pytest.fixture(scope="module")
def plans():
    x, h, m, f = real_plans(limit=24, seed=3)
    m = m.copy()
    m[:3, 0] = False  # episode starts: the oldest pose missing
    m[3, :] = False  # no history at all
    noisy = f + np.random.default_rng(0).normal(0.0, 0.3, f.shape) * [1, 1, 0.1]
    return {"emulated": x, "recorded": f, "iid": noisy}, h, m


def test_roughness_and_weight_match_numpy(x64, plans):
    sets, h, m = plans
    w = cost.Weights()
    for name, x in sets.items():
        for i in range(len(x)):
            prob = make_problem(x[i], h[i], m[i], eco.Boundary(), dt=0.5)
            want = numpy_roughness(x[i], h[i], m[i])
            np.testing.assert_allclose(float(cost.roughness(prob)), want, rtol=1e-10, err_msg=name)
            got = float(cost.adaptive_weights(prob, w).w_d)
            np.testing.assert_allclose(got, numpy_weight(want), rtol=1e-10, err_msg=name)


def test_weight_orders_clean_above_noisy(x64, plans):
    """Recorded futures get a larger w_d than the same windows with noise; bounds hold."""
    sets, h, m = plans
    w = cost.Weights(3.0, 8.0, 0.05)

    def weights(x):
        return np.array([
            float(cost.adaptive_weights(make_problem(x[i], h[i], m[i], eco.Boundary()), w).w_d)
            for i in range(len(x))
        ])  # fmt: skip

    clean, noisy = weights(sets["recorded"]), weights(sets["iid"])
    assert np.median(clean) > 5 * np.median(noisy)
    for v in (clean, noisy, weights(sets["emulated"])):
        assert np.all(v >= 0.05) and np.all(v <= cost.ADAPTIVE_CAP * 3.0)


def test_refine_equals_fixed_per_plan_weights_and_scipy(x64, plans):
    """adaptive = refine with those weights given per plan = scipy's minimiser of that J."""
    sets, h, m = plans
    x = sets["iid"][:8]
    cfg = eco.RefineConfig(turn="scaled", deviation="adaptive")
    got = eco.refine(x, h[:8], m[:8], config=cfg)
    wd = np.array([numpy_weight(numpy_roughness(x[i], h[i], m[i])) for i in range(8)])
    fixed = eco.refine(
        x, h[:8], m[:8], config=cfg.replace(deviation="fixed"),
        weights=eco.Weights(np.full(8, 3.0), np.full(8, 8.0), wd),
    )  # fmt: skip
    np.testing.assert_allclose(got.poses, fixed.poses, atol=1e-9)
    for i in range(8):
        ref, _, _ = scipy_refine_fast(
            x[i], h[i], m[i], w=(3.0, 8.0, wd[i]), turn="scaled", maxiter=2000, ftol=1e-15,
            gtol=1e-12,
        )  # fmt: skip
        np.testing.assert_allclose(got.poses[i], ref, atol=2e-4)


def test_clean_plans_barely_move_noisy_plans_are_smoothed(x64, plans):
    """Do no harm on recorded futures; the paper's fixed weights move them far more."""
    sets, h, m = plans
    f = sets["recorded"]
    adaptive = eco.refine(f, h, m, config=eco.RefineConfig(turn="scaled", deviation="adaptive"))
    paper = eco.refine(f, h, m, config=eco.RefineConfig(turn="scaled"))
    move_a = np.linalg.norm(adaptive.poses[..., :2] - f[..., :2], axis=-1).mean()
    move_p = np.linalg.norm(paper.poses[..., :2] - f[..., :2], axis=-1).mean()
    assert move_a < 0.1 and move_a < 0.5 * move_p
    noisy = sets["iid"]
    out = eco.refine(noisy, h, m, config=eco.RefineConfig(turn="scaled", deviation="adaptive"))
    ade_in = np.linalg.norm(noisy[..., :2] - f[..., :2], axis=-1).mean()
    ade_out = np.linalg.norm(out.poses[..., :2] - f[..., :2], axis=-1).mean()
    assert ade_out < 0.85 * ade_in
    np.testing.assert_array_equal(out.poses[:, -1], noisy[:, -1])  # the endpoint exact


def test_refiner_and_float32_agree(plans):
    sets, h, m = plans
    x = sets["emulated"][:4]
    cfg = eco.RefineConfig(deviation="adaptive", dtype="float32")
    a = eco.refine(x, h[:4], m[:4], config=cfg).poses
    b = eco.Refiner(6, 2, batch=(4,), config=cfg)(x, h[:4], m[:4]).poses
    np.testing.assert_array_equal(a, b)


def test_bad_deviation_names_the_field():
    with pytest.raises(ValueError, match="deviation"):
        eco.RefineConfig(deviation="scale")


def test_gradient_through_the_adaptive_weights_matches_finite_differences(x64, plans):
    """w_d depends on the plan: jax.grad of a refined waypoint includes that path."""
    import jax
    import jax.numpy as jnp

    sets, h, m = plans
    x, h, m = (jnp.asarray(a[4:8]) for a in (sets["iid"], h, m))
    cfg = eco.RefineConfig(turn="scaled", deviation="adaptive")

    def f(p):
        return jnp.sum(eco.refine(p, h, m, config=cfg).poses[:, 2, :2] ** 2)

    g = jax.grad(f)(x)
    for i, j, c in ((1, 1, 0), (2, 3, 1), (0, 0, 2)):
        e = jnp.zeros_like(x).at[i, j, c].set(1e-6)
        fd = (f(x + e) - f(x - e)) / 2e-6
        np.testing.assert_allclose(float(g[i, j, c]), float(fd), rtol=1e-4, atol=1e-6)
