import jax
import jax.numpy as jnp
import numpy as np
import pytest

import eco_jax as eco
from eco_jax import boundary, cost
from eco_jax.solvers import lbfgs

from . import helpers, reference


@pytest.fixture(scope="module")
def real():
    return helpers.real_plans(limit=40, seed=1)


def test_endpoint_bit_exact_and_shapes(real):
    plans, h, m, _ = real
    res = eco.refine(plans, h, m)
    assert isinstance(res.plan, np.ndarray) and res.plan.shape == plans.shape
    assert res.poses.shape == plans.shape and res.objective.shape == plans.shape[:1]
    np.testing.assert_array_equal(res.plan[:, -1], plans[:, -1])
    assert res.converged.dtype == bool and res.iterations.dtype.kind == "i"
    assert np.all(res.objective <= res.initial_objective)
    assert np.all(np.isfinite(res.plan))
    # refinement changed the intermediate waypoints of noisy plans
    assert np.abs(res.plan[:, :-1] - plans[:, :-1]).max() > 0.01


def test_position_only_plans(x64, real):
    plans, h, m, _ = real
    res = eco.refine(plans[:8, :, :2], h[:8], m[:8])
    assert res.plan.shape == (8, 6, 2) and res.poses.shape == (8, 6, 3)
    np.testing.assert_array_equal(res.plan[:, -1], plans[:8, -1, :2])
    heads = np.asarray(eco.headings_from_positions(plans[:8, :, :2]))
    np.testing.assert_array_equal(res.poses[:, -1, 2], heads[:, -1])


def test_first_waypoint_variant_pins_both_ends(real):
    plans, h, m, _ = real
    res = eco.refine(plans[:8], h[:8], m[:8], boundary=eco.Boundary("first_waypoint", "pinned"))
    np.testing.assert_array_equal(res.plan[:, [0, -1]], plans[:8, [0, -1]])
    free = eco.refine(plans[:8], h[:8], m[:8], boundary=eco.Boundary("history", "free"))
    assert np.abs(free.plan[:, -1] - plans[:8, -1]).max() > 1e-4


def test_straight_line_is_a_fixed_point():
    x0 = np.stack([4.0 * np.arange(1, 7), np.zeros(6), np.zeros(6)], -1)
    h = np.array([[-8.0, 0.0, 0.0], [-4.0, 0.0, 0.0]])
    res = eco.refine(x0, h)
    np.testing.assert_allclose(res.plan, x0, atol=1e-9)
    assert res.objective == pytest.approx(0.0, abs=1e-12)


def test_batch_shape_equals_one_by_one(real):
    plans, h, m, _ = real
    p = plans[:6].reshape(2, 3, 6, 3)
    res = eco.refine(p, h[:6].reshape(2, 3, 2, 3), m[:6].reshape(2, 3, 2))
    assert res.plan.shape == (2, 3, 6, 3) and res.objective.shape == (2, 3)
    for i in range(6):
        one = eco.refine(plans[i], h[i], m[i])
        np.testing.assert_allclose(res.plan.reshape(6, 6, 3)[i], one.plan, atol=1e-9)
        assert res.objective.reshape(6)[i] == pytest.approx(float(one.objective), rel=1e-9)


def test_two_pi_heading_invariance(real):
    plans, h, m, _ = real
    p2 = plans[:8].copy()
    p2[:, 2, 2] += 2 * np.pi
    h2 = h[:8].copy()
    h2[:, 1, 2] -= 2 * np.pi
    a = eco.refine(plans[:8], h[:8], m[:8])
    b = eco.refine(p2, h2, m[:8])
    np.testing.assert_allclose(b.plan[..., :2], a.plan[..., :2], atol=1e-6)
    np.testing.assert_allclose(np.cos(b.plan[..., 2] - a.plan[..., 2]), 1.0, atol=1e-9)
    np.testing.assert_allclose(b.objective, a.objective, rtol=1e-6, atol=1e-9)


_solve = jax.jit(lbfgs.solve, static_argnames="config")


def test_rigid_motion_invariance_of_the_solution(x64, real):
    plans, h, m, _ = real
    rng = np.random.default_rng(0)
    for i in range(4):
        problem = boundary.make_problem(jnp.asarray(plans[i]), h[i], m[i], eco.Boundary())
        base = _solve(problem.ref, problem, cost.Weights(), lbfgs.LbfgsConfig())
        phi, t = rng.uniform(-np.pi, np.pi), rng.uniform(-30, 30, 2)
        rot = jnp.array([[np.cos(phi), np.sin(phi)], [-np.sin(phi), np.cos(phi)]])

        def move(q, rot=rot, phi=phi, t=t):
            return jnp.concatenate([q[:, :2] @ rot + jnp.asarray(t)[None], q[:, 2:] + phi], axis=1)

        moved = problem._replace(ref=move(problem.ref), anchor=move(problem.anchor))
        out = _solve(moved.ref, moved, cost.Weights(), lbfgs.LbfgsConfig())
        np.testing.assert_allclose(np.asarray(out.x), np.asarray(move(base.x)), atol=1e-5)
        assert float(out.value) == pytest.approx(float(base.value), rel=1e-6, abs=1e-9)


def test_float32_works(real):
    plans, h, m, _ = real
    res = eco.refine(plans[:16], h[:16], m[:16], dtype="float32")
    assert res.plan.dtype == np.float32
    np.testing.assert_array_equal(res.plan[:, -1], plans[:16, -1].astype(np.float32))
    assert np.all(res.objective <= res.initial_objective)
    ref = eco.refine(plans[:16], h[:16], m[:16])
    # float32 reaches the float64 optimum to its documented tolerance
    np.testing.assert_allclose(res.objective, ref.objective, rtol=1e-3, atol=1e-3)


def test_jax_arrays_in_jax_arrays_out(real):
    plans, h, m, _ = real
    res = eco.refine(jnp.asarray(plans[:2]), jnp.asarray(h[:2]), jnp.asarray(m[:2]))
    assert isinstance(res.plan, jax.Array) and isinstance(res.objective, jax.Array)
    # CPU arrays take the numpy path's host-side preparation: the same results bit for bit
    ref = eco.refine(plans[:2], h[:2], m[:2])
    for name, a, b in zip(res._fields, res, ref, strict=True):
        assert a.dtype == b.dtype, name
        np.testing.assert_array_equal(np.asarray(a), b, err_msg=name)


def test_failed_solve_returns_unmodified_plan(real, monkeypatch):
    plans, h, m, _ = real
    from eco_jax.solvers._result import SolverResult

    def broken(x0, problem, weights, config, *, turn="paper"):
        bad = x0.at[1, 0].set(jnp.nan)
        return SolverResult(bad, jnp.nan, jnp.nan, jnp.asarray(3), jnp.asarray(True))

    monkeypatch.setattr(lbfgs, "solve", broken)
    eco.refine.__globals__["batch_program"].clear_cache()
    try:
        res = eco.refine(plans[:3], h[:3], m[:3], solver="lbfgs")
    finally:
        eco.refine.__globals__["batch_program"].clear_cache()
    np.testing.assert_array_equal(res.plan, plans[:3])
    assert not res.converged.any() and np.all(res.status == 2)
    np.testing.assert_allclose(res.objective, res.initial_objective)


@pytest.mark.slow
def test_objective_matches_or_beats_scipy_on_real_logs(x64):
    plans, h, m, _ = helpers.real_plans(stride=0.5, seed=7)
    assert len(plans) >= 200
    res = eco.refine(plans, h, m)
    ours, theirs = [], []
    for i in range(len(plans)):
        _, j, _ = reference.scipy_refine_fast(plans[i], h[i], m[i])
        theirs.append(j)
        # our reported objective is the paper's J of our plan
        ours.append(reference.objective(res.plan[i], plans[i], h[i], m[i]))
    ours, theirs = np.array(ours), np.array(theirs)
    np.testing.assert_allclose(res.objective, ours, rtol=1e-9, atol=1e-12)
    ok = ours <= theirs * (1 + 1e-6) + 1e-12
    assert ok.mean() >= 0.99, (ok.mean(), np.sort(ours / theirs)[-5:])


BAD = [
    (dict(plans=np.zeros(6)), "plans"),
    (dict(plans=np.zeros((4, 6, 4))), "plans"),
    (dict(plans=np.zeros((4, 2, 3))), "N >= 3"),
    (dict(plans=np.zeros((4, 6, 3)), history=np.zeros((3, 2, 3))), "history batch shape"),
    (dict(plans=np.zeros((4, 6, 3)), history=np.zeros((4, 2, 2))), "history must"),
    (
        dict(
            plans=np.zeros((4, 6, 3)),
            history=np.zeros((4, 2, 3)),
            history_mask=np.ones((4, 3), bool),
        ),
        "history_mask",
    ),
    (dict(plans=np.zeros((6, 3)), history_mask=np.ones(2, bool)), "history_mask"),
]


@pytest.mark.parametrize("kwargs,match", BAD)
def test_bad_shapes_raise(kwargs, match):
    with pytest.raises(ValueError, match=match) as e:
        eco.refine(**kwargs)
    assert "shape" in str(e.value) or "N >= 3" in str(e.value)


def test_nonfinite_values_name_first_batch_index():
    p = np.ones((2, 3, 6, 3))
    p[1, 2, 4, 0] = np.nan
    with pytest.raises(ValueError, match=r"plans has non-finite values at batch index \(1, 2\)"):
        eco.refine(p)
    h = np.zeros((2, 3, 2, 3))
    h[0, 1, 0, 2] = np.inf
    with pytest.raises(ValueError, match=r"history has non-finite values at batch index \(0, 1\)"):
        eco.refine(np.ones((2, 3, 6, 3)), h)
    mask = np.ones((2, 3, 2), bool)
    mask[0, 1, 0] = False  # a missing pose may be NaN
    h[0, 1, 0, 2] = np.nan
    eco.refine(np.ones((2, 3, 6, 3)) * np.arange(1, 7)[:, None], h, mask)


def test_bad_options_raise():
    p = np.ones((6, 3))
    with pytest.raises(ValueError, match="dt"):
        eco.refine(p, dt=-0.5)
    with pytest.raises(ValueError, match="weights.w_c"):
        eco.refine(p, weights=eco.Weights(3.0, -1.0, 0.05))
    with pytest.raises(ValueError, match="boundary.end"):
        eco.refine(p, boundary=eco.Boundary("history", "floating"))
    with pytest.raises(ValueError, match="solver"):
        eco.refine(p, solver="newton")
    with pytest.raises(ValueError, match="dtype"):
        eco.refine(p, dtype="float16")


# not a real numeric array (eco_jax issue 15): ValueError naming the argument, before any cast
_PLAN = np.cumsum(np.full((6, 3), 0.5), axis=0)
_HIST = np.array([[-2.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
NOT_REAL = [
    (dict(plans=np.array([[None, 1]] * 6)), "plans"),  # the example
    (dict(plans=_PLAN.astype(object)), "plans"),  # numbers, but an object array
    (dict(plans=[[None, 1.0]] * 6), "plans"),
    (dict(plans=np.full((6, 2), "1.0")), "plans"),
    (dict(plans=_PLAN + 0j), "plans"),
    (dict(plans=[[1.0, 2.0], [1.0], [2.0, 3.0], [3.0, 4.0]]), "plans"),  # ragged
    (dict(plans=np.ones((6, 3), bool)), "plans"),
    (dict(plans=jnp.asarray(_PLAN + 0j)), "plans"),
    (dict(plans=_PLAN, history=_HIST.astype(str)), "history"),
    (dict(plans=_PLAN, history=[[-2.0, 0.0, None], [-1.0, 0.0, 0.0]]), "history"),
    (dict(plans=_PLAN, history=_HIST + 1j), "history"),
    (dict(plans=_PLAN, history=_HIST, history_mask=np.array([True, None])), "history_mask"),
    (dict(plans=_PLAN, history=_HIST, history_mask=np.array(["yes", "no"])), "history_mask"),
    (dict(plans=_PLAN, history=_HIST, history_mask=np.ones(2, complex)), "history_mask"),
    (dict(plans=_PLAN, weights=eco.Weights(w_s="3")), "weights.w_s"),
    (dict(plans=_PLAN, weights=eco.Weights(w_d=np.array(0.05 + 0j))), "weights.w_d"),
    (dict(plans=_PLAN, dt="0.5"), "dt"),
    (dict(plans=_PLAN, dt=None), "dt"),
    (dict(plans=_PLAN, dt=0.5j), "dt"),
]


@pytest.mark.parametrize("kwargs,name", NOT_REAL)
def test_not_a_real_numeric_array_raises_naming_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name} must be a real numeric"):
        eco.refine(**kwargs)


def test_not_real_under_jit_raises_at_trace_time():
    with pytest.raises(ValueError, match="^plans must be a real numeric array, got dtype complex"):
        jax.jit(lambda p: eco.refine(p).plan)(jnp.asarray(_PLAN + 0j))


def test_integer_plans_are_real_numbers():
    res = eco.refine(np.round(_PLAN * 2).astype(np.int32))
    assert np.isfinite(res.objective) and res.plan.dtype == np.float64


# ---- turn-penalty variants and the do-no-harm guard (eco_jax issue 16)


def _moves(res, plans):
    return np.linalg.norm(res.poses[..., :2] - plans[..., :2], axis=-1)


@pytest.mark.slow
@pytest.mark.parametrize("n", [6, 8])
def test_scaled_turn_leaves_feasible_arcs_feasible(x64, n):
    """Perfect constant-speed arcs with feasible yaw rates (2-35 m/s x 0-3.5 m/s^2, consistent
    history): with turn="scaled" the deficit stays 0, no waypoint moves more than 0.10 m beyond
    what the same refine without a turn term moves it, straight lines are fixed points and the
    endpoint is bit-exact. The paper's turn penalty distorts many of them (issue 16)."""
    plans, hist, meta = helpers.arc_grid(n)
    assert np.all(np.asarray(eco.deficit(plans, hist, None, 0.5)) == 0)
    res = {t: eco.refine(plans, hist, turn=t, dt=0.5) for t in ("scaled", "none")}
    for t, r in res.items():
        assert np.all(np.asarray(eco.deficit(r.poses, hist, None, 0.5)) == 0), t
        np.testing.assert_array_equal(r.plan[:, -1], plans[:, -1])
        straight = meta[:, 1] == 0
        np.testing.assert_allclose(r.plan[straight], plans[straight], atol=1e-9)
        assert np.all(r.status == eco.CONVERGED), (t, r.status)
    excess = _moves(res["scaled"], plans) - _moves(res["none"], plans)
    assert excess.max() <= 0.10, (excess.max(), meta[np.argmax(excess.max(-1))])


def test_guard_rule_reverts_the_rows_whose_deficit_rose(x64):
    """The guard's rule alone (``refine._guard``, no solve): rows whose candidate deficit is
    above the input's come back as the input, status HARMFUL, converged False, objective j0;
    the others keep the candidate and their status."""
    plans, hist, _ = helpers.arc_grid(6)
    b = len(plans)
    rng = np.random.default_rng(0)
    x = plans + np.where(np.arange(b)[:, None, None] % 3 == 0, 1.5, 0.0) * rng.normal(
        size=plans.shape
    )  # every third row kinked (deficit up), the others unchanged
    mask = np.ones(hist.shape[:2], bool)
    j0, j1 = np.full(b, 2.0), np.full(b, 1.0)
    conv, status = np.ones(b, bool), np.full(b, eco.CONVERGED)
    guard = jax.jit(eco.refine.__globals__["_guard"], static_argnums=10)
    for d in (3, 2):  # poses; positions only (the deficit of the derived headings)
        args = (plans, x, j0, j1, conv, status, hist, mask, 0.5, eco.Limits(), d)
        x_g, j_g, c_g, s_g = guard(*args)
        d_in = np.asarray(eco.deficit(plans[..., :d], hist, None, 0.5))
        rose = np.asarray(eco.deficit(x[..., :d], hist, None, 0.5)) > d_in
        assert rose.sum() >= 5 and not rose.all()
        np.testing.assert_array_equal(np.asarray(s_g) == eco.HARMFUL, rose)
        np.testing.assert_array_equal(np.asarray(x_g)[rose], plans[rose])
        np.testing.assert_array_equal(np.asarray(x_g)[~rose], x[~rose])
        np.testing.assert_array_equal(np.asarray(c_g), ~rose)
        np.testing.assert_array_equal(np.asarray(j_g), np.where(rose, 2.0, 1.0))


@pytest.mark.slow
def test_guard_reverts_exactly_the_rows_whose_deficit_rose(x64):
    """guard="deficit" with the paper's objective on the arc grid (where it distorts plans):
    the guarded output never has a higher deficit than its input, and the reverted rows (status
    HARMFUL, converged False, the input plan bit for bit) are exactly those whose unguarded
    deficit rose; every other row is the unguarded result (position-only plans: the rule test
    above)."""
    plans, hist, _ = helpers.arc_grid(6)
    for p in (plans,):
        free = eco.refine(p, hist, dt=0.5)
        safe = eco.refine(p, hist, dt=0.5, guard="deficit", limits="paper")
        d_in = np.asarray(eco.deficit(p, hist, None, 0.5))
        d_free = np.asarray(eco.deficit(free.plan, hist, None, 0.5))
        d_safe = np.asarray(eco.deficit(safe.plan, hist, None, 0.5))
        rose = d_free > d_in
        assert rose.sum() >= 5, "the paper's objective should distort some arcs"
        assert np.all(d_safe <= d_in)
        np.testing.assert_array_equal(safe.status == eco.HARMFUL, rose)
        np.testing.assert_array_equal(safe.plan[rose], p[rose])
        assert not safe.converged[rose].any()
        np.testing.assert_allclose(safe.objective[rose], safe.initial_objective[rose])
        np.testing.assert_allclose(safe.plan[~rose], free.plan[~rose], atol=1e-9)
        np.testing.assert_array_equal(safe.status[~rose], free.status[~rose])
    assert eco.HARMFUL == 4 and eco.refine.__globals__["STATUS_NAMES"][4] == "harmful"


def test_turn_and_guard_options_are_validated():
    x0 = np.stack([4.0 * np.arange(1, 7), np.zeros(6), np.zeros(6)], -1)
    with pytest.raises(ValueError, match="turn must be one of"):
        eco.refine(x0, turn="sin")
    with pytest.raises(ValueError, match="guard must be one of"):
        eco.refine(x0, guard="com")
    with pytest.raises(ValueError, match="limits must be one of"):
        eco.refine(x0, guard="deficit", limits="fast")


@pytest.mark.slow
def test_scaled_turn_matches_or_beats_scipy_on_real_logs(x64):
    """turn="scaled": our objective is the independent reference's, and at or below scipy
    L-BFGS-B's on >= 99 % of real-log plans (both starts from the policy's plan)."""
    plans, h, m, _ = helpers.real_plans(stride=0.5, seed=7, limit=200)
    res = eco.refine(plans, h, m, turn="scaled", dt=0.5)
    np.testing.assert_array_equal(res.plan[:, -1], plans[:, -1])
    ours, theirs = [], []
    for i in range(len(plans)):
        _, j, _ = reference.scipy_refine_fast(plans[i], h[i], m[i], turn="scaled", dt=0.5)
        theirs.append(j)
        ours.append(reference.objective(res.plan[i], plans[i], h[i], m[i], turn="scaled"))
    ours, theirs = np.array(ours), np.array(theirs)
    np.testing.assert_allclose(res.objective, ours, rtol=1e-9, atol=1e-12)
    ok = ours <= theirs * (1 + 1e-6) + 1e-12
    assert ok.mean() >= 0.99, (ok.mean(), np.sort(ours / theirs)[-5:])


# ---- batch-size buckets (eco_jax issue 31): one compiled program per bucket, padding inert

refine_module = __import__("importlib").import_module("eco_jax.refine")


def test_bucket_sizes():
    assert [refine_module.bucket(b) for b in (0, 1, 2, 8, 9, 64, 65, 4096, 4097, 10**6)] == [
        1, 1, 8, 8, 64, 64, 512, 4096, 4096, 4096,
    ]  # fmt: skip
    assert refine_module.BUCKETS == tuple(sorted(refine_module.BUCKETS))


def test_batch_sizes_share_their_buckets_program(real, monkeypatch):
    """B = 1..20 with buckets (1, 4, 16): three programs, not twenty; every plan's result is
    the one it gets alone in its bucket (the same program: bit for bit), padding rows never
    reach the output, and B = 20 runs as two chunks of 16 (the last one padded)."""
    plans, h, m, _ = real
    monkeypatch.setattr(refine_module, "BUCKETS", (1, 4, 16))
    refine_module.batch_program.clear_cache()
    try:
        results = {b: eco.refine(plans[:b], h[:b], m[:b]) for b in range(1, 21)}
        assert refine_module.batch_program._cache_size() == 3
    finally:
        refine_module.batch_program.clear_cache()
    alone16 = eco.refine(plans[16:20], h[16:20], m[16:20])  # bucket 4 program
    for b, res in results.items():
        assert res.plan.shape == plans[:b].shape and res.status.shape == (b,)
        want = results[16] if b <= 16 else results[20]
        size = refine_module.bucket(b)
        for name in ("poses", "objective", "iterations", "status", "converged"):
            got, ref = getattr(res, name), getattr(want, name)[:b]
            if size == 16 or b > 16:
                np.testing.assert_array_equal(got[:16], ref[:16], err_msg=f"{name}, B = {b}")
            else:  # another bucket's program: the same answer to round-off
                np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9, err_msg=name)
    np.testing.assert_allclose(results[20].poses[16:], alone16.poses, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(results[20].iterations[16:], alone16.iterations)


def test_padding_never_takes_a_column(x64):
    """solve_columns(count=c): jobs from c on keep their starts and zero steps, and the first c
    are solved exactly as without padding (the same program, bit for bit)."""
    from eco_jax.solvers import batched_lm

    plans, h, m, _ = helpers.real_plans(limit=12, seed=3)
    ref = jnp.asarray(plans)
    problems = jax.vmap(lambda r, hh, mm: boundary.make_problem(r, hh, mm, eco.Boundary()))(
        ref, jnp.asarray(h), jnp.asarray(m)
    )
    w = eco.Weights(*(jnp.full(12, v) for v in eco.Weights()))
    config = eco.GaussNewtonConfig()
    run = jax.jit(lambda c: batched_lm.solve_batch(ref, problems, w, config, columns=4, count=c))
    full, part = run(jnp.int32(12)), run(jnp.int32(7))
    np.testing.assert_array_equal(part.x[:7], full.x[:7])
    np.testing.assert_array_equal(part.num_steps[:7], full.num_steps[:7])
    assert np.all(np.asarray(part.num_steps[7:]) == 0) and np.all(full.num_steps[7:] > 0)
    np.testing.assert_array_equal(part.x[7:, :, :2], ref[7:, :, :2])  # the starts (pinned too)


@pytest.mark.parametrize("kind", ["numpy", "jax"])
def test_traced_weights_with_concrete_plans(real, kind):
    """jax.grad with respect to the weights only (tune's case): concrete plans, traced weights
    take the traced path, whatever the plans' kind; the gradient matches central differences."""
    plans, h, m, _ = real
    p = plans[:2] if kind == "numpy" else jnp.asarray(plans[:2])

    def total(w_d):
        res = eco.refine(p, h[:2], m[:2], weights=eco.Weights(3.0, 8.0, w_d))
        return jnp.sum(res.objective)

    g = jax.grad(total)(0.05)
    fd = (total(0.05 + 1e-6) - total(0.05 - 1e-6)) / 2e-6
    np.testing.assert_allclose(g, fd, rtol=1e-4)
