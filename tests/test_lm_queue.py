"""The batched LM work queue (solvers/lm_queue.py) against the per-plan LM solve it replaces.

Reference: ``gauss_newton.solve`` vmapped plan by plan (both starts side by side), on real-log
plans; the queue must give the same answers (it runs the same iterations, only scheduled
differently, and skips second starts that cannot win) and the same implicit gradients.
"""

import importlib

import jax
import jax.numpy as jnp
import numpy as np

import eco_jax as eco
from eco_jax import cost
from eco_jax.boundary import Boundary, make_problem
from eco_jax.solvers import GaussNewtonConfig, gauss_newton, lm_queue

from . import helpers

refine_module = importlib.import_module("eco_jax.refine")


def _batch(limit, seed=0):
    plans, hist, mask, _ = helpers.real_plans(n=6, stride=0.5, limit=limit, seed=seed)
    return jnp.asarray(plans), jnp.asarray(hist), jnp.asarray(mask)


def _problems(plans, hist, mask):
    return jax.vmap(make_problem, in_axes=(0, 0, 0, None))(plans, hist, mask, Boundary())


def test_queue_matches_the_per_plan_solve(x64):
    plans, hist, mask = _batch(160)
    problems = _problems(plans, hist, mask)
    b = plans.shape[0]
    w = cost.Weights(*(jnp.full((b,), v) for v in cost.Weights()))
    cfg = GaussNewtonConfig()
    per_plan = jax.jit(jax.vmap(gauss_newton.solve, in_axes=(0, 0, 0, None)), static_argnums=3)
    ref = per_plan(plans, problems, w, cfg)
    for lanes in (7, 64):  # a lane count that does not divide the jobs, and the default
        got = jax.jit(lm_queue.solve_batch, static_argnums=(3, 4))(plans, problems, w, cfg, lanes)
        np.testing.assert_allclose(got.value, ref.value, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(got.converged, ref.converged)
        np.testing.assert_array_equal(got.x[:, -1], plans[:, -1])  # pins, bit for bit
        same = np.isclose(got.value, ref.value, rtol=1e-12)
        diff = np.array(got.x - ref.x)
        diff[..., 2] = np.asarray(eco.wrap(diff[..., 2]))  # either start's heading branch
        assert np.abs(diff)[same].max() < 1e-6
        assert np.all(got.num_steps <= cfg.maxiter)


def test_refine_routes_large_lm_batches_through_the_queue(x64):
    plans, hist, mask = _batch(refine_module.QUEUE_MIN_BATCH + 5, seed=3)
    big = eco.refine(plans, hist, mask)
    small = [eco.refine(plans[i : i + 8], hist[i : i + 8], mask[i : i + 8]) for i in (0, 64, 128)]
    for i, s in zip((0, 64, 128), small, strict=True):
        np.testing.assert_allclose(big.objective[i : i + 8], s.objective, rtol=1e-9)
        np.testing.assert_array_equal(big.status[i : i + 8], s.status)
    # the queue path is the one that ran: the per-plan path reports the max over both starts
    assert big.plan.shape == plans.shape


def test_queue_gradients_match_the_per_plan_gradients(x64, monkeypatch):
    """Implicit gradients through the queue (its zero-iteration polish solve) equal those of the
    per-plan path on the same batch, w.r.t. the weights and the plans."""
    plans, hist, mask = _batch(refine_module.QUEUE_MIN_BATCH)
    c = jnp.asarray(np.random.default_rng(0).standard_normal(plans.shape))

    def loss(log_w, p):
        w = eco.Weights(*jnp.exp(log_w))
        poses = eco.refine(p, hist, mask, weights=w).poses
        return jnp.sum(poses[..., :2] * c[..., :2]) + jnp.sum(jnp.sin(poses[..., 2]) * c[..., 2])

    lw = jnp.log(jnp.asarray([3.0, 8.0, 0.05]))
    grad = jax.jit(jax.grad(loss, argnums=(0, 1)))
    g_w, g_p = grad(lw, plans)  # B = QUEUE_MIN_BATCH: the queue
    monkeypatch.setattr(refine_module, "QUEUE_MIN_BATCH", 10**9)
    jax.clear_caches()
    g_w_ref, g_p_ref = jax.jit(jax.grad(loss, argnums=(0, 1)))(lw, plans)  # per-plan path
    np.testing.assert_allclose(g_w, g_w_ref, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(g_p, g_p_ref, rtol=1e-6, atol=1e-9)
    assert np.abs(np.asarray(g_p)).max() > 0.1  # not trivially zero
