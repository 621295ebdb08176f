import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import eco_jax as eco
from eco_jax import boundary, cost

from . import helpers, reference

VARIANTS = list(itertools.product(("history", "first_waypoint"), ("pinned", "free")))


def _cases():
    """(candidate, x0, history, history_mask) from real logs and random walks, partial histories."""
    plans, hist, mask, _ = helpers.real_plans(limit=12, seed=3)
    rng = np.random.default_rng(0)
    out = []
    for i in range(len(plans)):
        x = plans[i] + 0.3 * rng.standard_normal(plans[i].shape)
        out.append((x, plans[i], hist[i], mask[i]))
    for seed in range(4):
        x0 = helpers.random_walk(8, seed)
        h = np.array([[-6.0, 0.2, 0.05], [-3.0, 0.1, 0.02]])
        m = np.array([seed % 2 == 0, True])
        out.append((x0 + 0.5 * rng.standard_normal(x0.shape), x0, h, m))
    out.append((helpers.random_walk(5, 9), helpers.random_walk(5, 8), None, None))
    return out


CASES = _cases()


@pytest.mark.parametrize("start,end", VARIANTS)
def test_objective_matches_numpy_reference(x64, start, end):
    for x, x0, h, m in CASES:
        ref = reference.objective(x, x0, h, m, start=start, end=end)
        got = float(eco.objective(x, x0, h, m, boundary=eco.Boundary(start, end)))
        assert got == pytest.approx(ref, rel=1e-10, abs=1e-12)


def test_weights_scale_terms(x64):
    x, x0, h, m = CASES[0]
    for w in [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.7, 2.0, 0.3)]:
        ref = reference.objective(x, x0, h, m, w=w)
        got = float(eco.objective(x, x0, h, m, weights=eco.Weights(*w)))
        assert got == pytest.approx(ref, rel=1e-10, abs=1e-12)


def test_fast_reference_matches_loop_reference(x64):
    for x, x0, h, m in CASES:
        for start, end in VARIANTS:
            f = reference.FastObjective(x0, h, m, start=start, end=end)
            v, g = f(x.ravel())
            v2, g2 = reference.objective_and_grad(x, x0, h, m, start=start, end=end)
            assert v == pytest.approx(v2, rel=1e-12)
            np.testing.assert_allclose(g, g2.ravel(), atol=1e-9)


_grad = jax.jit(jax.grad(lambda v, p: cost.solver_objective(v, p, cost.Weights())))
_values = jax.jit(jax.vmap(lambda v, p: cost.solver_objective(v, p, cost.Weights()), (0, None)))


@pytest.mark.parametrize("start,end", VARIANTS)
def test_grad_matches_central_differences(x64, start, end):
    bc = eco.Boundary(start, end)
    for x, x0, h, m in CASES[:6]:
        problem = boundary.make_problem(jnp.asarray(x0), h, m, bc)
        g = np.asarray(_grad(jnp.asarray(x), problem))
        eps = 1e-6
        steps = eps * np.eye(x.size).reshape((x.size,) + x.shape)
        fp = np.asarray(_values(jnp.asarray(x + steps), problem))
        fm = np.asarray(_values(jnp.asarray(x - steps), problem))
        fd = ((fp - fm) / (2 * eps)).reshape(x.shape)
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(fd).max()))


def test_residuals_sum_of_squares_is_solver_objective(x64):
    for x, x0, h, m in CASES:
        for start, end in VARIANTS:
            problem = boundary.make_problem(jnp.asarray(x0), h, m, eco.Boundary(start, end))
            w = cost.Weights(2.0, 5.0, 0.3)
            r = cost.residuals(jnp.asarray(x), problem, w)
            np.testing.assert_allclose(
                float(jnp.sum(r**2)),
                float(cost.solver_objective(jnp.asarray(x), problem, w)),
                rtol=1e-12,
            )


def test_hand_computed_values():
    # straight line at constant speed continuing a straight constant-speed history: S = C = D = 0
    x0 = np.stack([4.0 * np.arange(1, 7), np.zeros(6), np.zeros(6)], -1)
    h = np.array([[-8.0, 0.0, 0.0], [-4.0, 0.0, 0.0]])
    assert float(eco.objective(x0, x0, h)) == 0.0
    # one kinked waypoint: hand-computed S, C, D
    x = x0.copy()
    x[2, 1] = 1.0  # p = (12, 1); the triples around it have second differences of +-1, -2
    t = cost.terms(jnp.asarray(x), boundary.make_problem(jnp.asarray(x0), h, None, eco.Boundary()))
    assert float(t.smoothness) == pytest.approx(1 + 4 + 1)
    # cross products at rows x_1, x_2, x_3: 4*1 = 4, -(4*1 + 4*1) = -8, 4 -> (4-.5)^2*2 + 7.5^2
    assert float(t.turn_penalty) == pytest.approx(2 * 3.5**2 + 7.5**2)
    assert float(t.deviation) == pytest.approx(1.0)


def test_turn_penalty_gate_on_short_segments():
    # a sharp turn with a 0.05 m segment is not penalised
    z = jnp.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.05, 5.0, 0.0]])
    assert float(cost.turn_penalty(z, jnp.ones(1, bool))) == 0.0
    z = jnp.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 5.0, 0.0]])
    assert float(cost.turn_penalty(z, jnp.ones(1, bool))) == pytest.approx(4.5**2)
    assert float(cost.turn_penalty(z, jnp.zeros(1, bool))) == 0.0


def test_heading_wrap_in_smoothness_and_deviation():
    z = jnp.array([[0.0, 0.0, np.pi - 0.1], [1.0, 0.0, -np.pi + 0.1], [2.0, 0.0, -np.pi + 0.3]])
    # unwrapped headings pi-0.1, pi+0.1, pi+0.3: zero second difference
    assert float(cost.smoothness(z, jnp.ones(1, bool))) == pytest.approx(0.0, abs=1e-12)
    d = cost.deviation(z, z.at[:, 2].add(2 * np.pi))
    assert float(d) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("seed", range(2))
@pytest.mark.parametrize("name", ["smoothness", "turn_penalty"])
def test_cost_contract(name, seed):
    fn = getattr(cost, name)
    z = jnp.asarray(helpers.random_walk(9, seed, jitter=2.0))
    mask = jnp.ones(7, bool)
    v = fn(z, mask)
    assert v.shape == () and v.dtype == z.dtype
    np.testing.assert_allclose(jax.jit(fn)(z, mask), v, rtol=1e-6)
    vb = jax.vmap(fn, in_axes=(0, None))(jnp.stack([z, 2 * z]), mask)
    np.testing.assert_allclose(vb[0], v, rtol=1e-6)
    assert bool(jnp.isfinite(jax.grad(fn)(z, mask)).all())


def test_rigid_motion_invariance_of_terms(x64):
    rng = np.random.default_rng(5)
    z = helpers.random_walk(10, 4, jitter=1.5)
    for _ in range(3):
        phi, t = rng.uniform(-np.pi, np.pi), rng.uniform(-20, 20, 2)
        c, s = np.cos(phi), np.sin(phi)
        zr = z.copy()
        zr[:, :2] = z[:, :2] @ np.array([[c, s], [-s, c]]) + t
        zr[:, 2] = z[:, 2] + phi
        mask = jnp.ones(8, bool)
        for fn in (cost.smoothness, cost.turn_penalty):
            assert float(fn(jnp.asarray(zr), mask)) == pytest.approx(
                float(fn(jnp.asarray(z), mask)), rel=1e-9
            )
