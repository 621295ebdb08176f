"""Tests for studies: shapes of every study on real nuScenes windows, and one property each
(w_d -> large freezes the plan; pinned endpoints give dFDE = 0; the law's ECO deficit is below
every profile's base deficit), with independent re-computations where they are cheap."""

import dataclasses

import jax
import numpy as np
import pytest

from eco_jax import Weights, config, emulate, metrics, qp_smoother, refine, studies
from eco_jax.data import io

CFG = studies.StudyConfig(samples=2, max_windows=10)
W, S, N = 10, 2, 6

pytestmark = pytest.mark.slow  # each study compiles a batched solve (5-20 s on 2 shared cores)


@pytest.fixture(scope="module")
def inputs():
    return studies.study_inputs(io.load_sample(), CFG)


def _plans(inputs):
    with jax.enable_x64(True):
        return np.asarray(studies.paper._emulate(inputs, CFG, emulate.PROFILES[CFG.profile]))


def test_inputs_are_consecutive_real_windows(inputs):
    assert inputs.future.shape == (W, N, 3) and inputs.history.shape == (W, 2, 3)
    assert inputs.future.dtype == np.float64
    np.testing.assert_allclose(np.diff(inputs.t_now), CFG.eco.dt)  # one log, stride = dt


def test_sweep_shapes_and_large_wd_freezes_the_plan(inputs):
    grid = Weights(np.array([3.0, 3.0, 3.0]), np.array([8.0, 8.0, 8.0]), np.array([0.05, 5.0, 1e5]))
    res = studies.weight_sweep(inputs, CFG, grid)
    assert res.arrays["deficit_after"].shape == (3, W, S)
    assert res.arrays["moved"].shape == (3, W, S) and len(res.rows) == 4
    assert res.config == dataclasses.asdict(CFG)
    np.testing.assert_array_equal(res.weights["w_d"], grid.w_d)
    moved = res.arrays["moved"].mean(axis=(1, 2))
    assert moved[0] > moved[1] > moved[2]  # deviation weight freezes the plan
    assert moved[2] < 0.01 and moved[2] < 0.01 * moved[0], moved  # metres
    # the frozen cell keeps the base deficit, the paper cell lowers it
    base = res.arrays["deficit_before"].mean()
    assert abs(res.arrays["deficit_after"][2].mean() - base) < 0.05
    assert res.arrays["deficit_after"][0].mean() < base
    assert "w_s" in studies.format_table(res).splitlines()[0]


def test_default_grid_is_the_issue_grid():
    g = studies.default_grid()
    assert len(g.w_s) == 30
    assert set(np.round(g.w_s, 6)) == {1.0, 3.0, 9.0}
    assert set(np.round(g.w_d[:27], 6)) == set(np.round(0.05 * np.array([1 / 3, 1, 3]), 6))
    np.testing.assert_array_equal(g.w_d[27:], [0.5, 1.0, 5.0])


def test_multi_sample_profiles(inputs):
    res = studies.multi_sample(inputs, CFG)
    plans = _plans(inputs)
    for k in ("single", "mean", "eco"):
        assert res.arrays[k].shape == (N,)
        assert np.all((res.arrays[k] >= 0) & (res.arrays[k] <= 1))
    with jax.enable_x64(True):
        d = metrics.deficit(
            plans, inputs.history[:, None], inputs.history_mask[:, None], CFG.eco.dt
        )
    np.testing.assert_allclose(res.arrays["single"].mean(), np.mean(d), atol=1e-12)
    assert res.arrays["eco"].mean() < res.arrays["single"].mean()
    assert res.rows[-1][0] == "all" and len(res.rows) == N + 1


def test_boundary_ablation_one_call_four_variants(inputs):
    res = studies.boundary_ablation(inputs, CFG)
    assert [r[0] for r in res.rows] == [
        "history+pinned", "history+free", "first_waypoint+pinned", "first_waypoint+free"
    ]  # fmt: skip
    assert res.arrays["dfde"].shape == (4, W, S)
    # pinned endpoints never move: dFDE is exactly 0; free endpoints move
    np.testing.assert_array_equal(res.arrays["dfde"][[0, 2]], 0.0)
    assert np.abs(res.arrays["dfde"][[1, 3]]).max() > 0
    # the history+pinned variant is refine's default boundary
    plans = _plans(inputs)
    h = np.broadcast_to(inputs.history[:, None], (W, S, 2, 3))
    m = np.broadcast_to(inputs.history_mask[:, None], (W, S, 2))
    one = refine(plans, h, m, solver=CFG.eco.solver)
    with jax.enable_x64(True):
        d = metrics.deficit(one.poses, h, m, CFG.eco.dt)
    np.testing.assert_allclose(res.arrays["deficit_after"][0], d, atol=1e-12)
    assert res.notes and "paper's closed-loop ordering" in res.notes[0]


@pytest.fixture(scope="module")
def ladder(inputs):
    return studies.operator_ladder(inputs, CFG)


def _pinned_end(name: str) -> bool:
    """Whether a ladder row keeps the plan's endpoint (ECO's default boundary pins it)."""
    if name == "autoware_qp":
        return False
    if name.startswith("eco:"):
        return config.PRESETS[name.removeprefix("eco:")].boundary.end == "pinned"
    return True


def test_operator_ladder(ladder):
    res = ladder
    names = [r[0] for r in res.rows]
    assert names == list(studies.OPERATOR_NAMES) == list(res.arrays["operators"])
    assert names[:9] == ["raw", "spline", "savgol", "moving_average", "bicycle", "ensemble",
                         "autoware_qp", "autoware_qp_pinned", "eco"]  # fmt: skip
    assert names[9:] == [f"eco:{p}" for p in config.PRESETS] and "eco:paper" in names
    row = {n: i for i, n in enumerate(names)}
    assert res.arrays["deficit_after"].shape == (len(names), W, S)
    # every operator keeps ECO's pinned endpoint, but Autoware's end-free QP (its default)
    pinned = [row[n] for n in names if _pinned_end(n)]
    np.testing.assert_array_equal(res.arrays["dfde"][pinned], 0.0)
    assert np.abs(res.arrays["dfde"][row["autoware_qp"]]).max() > 0
    deficit = res.arrays["deficit_after"].mean(axis=(1, 2))
    assert deficit[row["eco"]] < deficit[0]  # ECO below the raw plans
    np.testing.assert_allclose(deficit[0], res.arrays["deficit_before"].mean())
    cost = res.arrays["tracker_cost"]
    assert cost.shape == deficit.shape + (W, S) and np.all(np.isfinite(cost)) and np.all(cost >= 0)
    # ECO's plans are cheaper for the tracker to follow than the raw plans (the paper's claim)
    assert cost[row["eco"]].mean() < cost[0].mean()
    # at the default options the configured "eco" row is the preset "paper"
    col = {c: i for i, c in enumerate(res.columns)}
    assert (
        res.rows[row["eco"]][1 : col["ms_per_plan"]]
        == res.rows[row["eco:paper"]][1 : col["ms_per_plan"]]
    )
    assert any("eco:paper" in note for note in res.notes)


def test_operator_ladder_qp_rows_are_qp_smoother_smooth(ladder, inputs):
    res = ladder
    names = list(res.arrays["operators"])
    plans = _plans(inputs)
    g = np.broadcast_to(inputs.future[:, None], plans.shape)
    h = np.broadcast_to(inputs.history[:, None], (W, S, 2, 3))
    m = np.broadcast_to(inputs.history_mask[:, None], (W, S, 2))
    for name, qp in qp_smoother.PEERS.items():
        i = names.index(name)
        with jax.enable_x64(True):
            x = np.asarray(qp_smoother.smooth(plans, config=qp, dt=CFG.eco.dt))
            d = metrics.deficit(x, h, m, CFG.eco.dt, CFG.eco.limits)
        np.testing.assert_allclose(res.arrays["deficit_after"][i], d, atol=1e-12)
        np.testing.assert_allclose(res.arrays["ade"][i], _ade(x, g), atol=1e-12)
        np.testing.assert_allclose(res.arrays["dfde"][i], _fde(x, g) - _fde(plans, g), atol=1e-12)
        if qp.pinned:  # the endpoint's position comes back bit for bit
            np.testing.assert_array_equal(x[..., -1, :2], plans[..., -1, :2])
            np.testing.assert_array_equal(res.arrays["dfde"][i], 0.0)


def _ade(x, g):
    """Independent ADE (numpy): mean waypoint distance, positions only."""
    return np.linalg.norm(x[..., :2] - g[..., :2], axis=-1).mean(-1)


def _fde(x, g):
    return np.linalg.norm(x[..., -1, :2] - g[..., -1, :2], axis=-1)


def test_operator_ladder_ade_and_time_per_plan(ladder, inputs):
    res = ladder
    names = list(res.arrays["operators"])
    col = {c: i for i, c in enumerate(res.columns)}
    plans = _plans(inputs)
    g = np.broadcast_to(inputs.future[:, None], plans.shape)
    with jax.enable_x64(True):
        raw = np.asarray(metrics.ade(plans, g))
    np.testing.assert_allclose(res.arrays["ade"][0], raw, atol=1e-12)
    np.testing.assert_allclose(raw, _ade(plans, g), atol=1e-12)
    # ade is absolute, dade its change from the raw plan's
    np.testing.assert_allclose(res.arrays["ade"] - res.arrays["ade"][0], res.arrays["dade"],
                               atol=1e-12)  # fmt: skip
    for i, r in enumerate(res.rows):
        assert r[col["ade_m"]] == pytest.approx(res.arrays["ade"][i].mean(), abs=1e-12)
        assert r[col["ms_per_plan"]] == res.arrays["ms_per_plan"][i] or i == 0
    ms = res.arrays["ms_per_plan"]
    assert np.isnan(ms[0])  # raw: nothing runs
    timed = [names.index(n) for n in names if n.startswith("eco") or n in qp_smoother.PEERS]
    assert np.all(np.isfinite(ms[timed])) and np.all(ms[timed] > 0)
    shared = ms[1 : 1 + len(studies.paper.BASELINES)]  # the baselines' one compiled call
    assert np.all(shared == shared[0]) and shared[0] > 0


def test_operator_ladder_figure_draws_every_row_but_raw(ladder):
    pytest.importorskip("matplotlib")
    from matplotlib.colors import to_hex

    from eco_jax import plotting
    from eco_jax.plotting import panels

    fig = plotting.study_figure(ladder, "Operator ladder", W, S)
    bars = fig.axes[0].patches
    names = [r[0] for r in ladder.rows[1:]]
    assert len(bars) == len(names)
    eco = [n == "eco" or n.startswith("eco:") for n in names]
    assert [to_hex(b.get_facecolor()) == panels.ECO for b in bars] == eco


def test_deficit_law_eco_below_every_base_deficit(inputs):
    profiles = ("regression_like", "uniad_like", "vavam_like", "steps_2")
    res = studies.deficit_law(inputs, CFG, profiles)
    assert res.arrays["deficit_before"].shape == (4, W, S)
    base, after = res.arrays["base"], res.arrays["after"]
    assert np.all(after < base), (base, after)
    assert after.max() < base.min()  # ECO's deficit is below every profile's base deficit
    assert -1.0 <= float(res.arrays["rho"]) <= 1.0
    assert base[-1] > base[0]  # steps_2 is rougher than regression_like
    assert "Spearman" in res.notes[0]
