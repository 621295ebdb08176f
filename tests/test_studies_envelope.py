"""Tests for studies.envelope: the arc generator against independent numpy kinematics and
quadrature, the feasibility filter, and on one quick study over the shared logs: perfect arcs
have input deficit 0, the recorded-futures split is exhaustive, every table row's numbers equal a
recount from the per-plan arrays, the CLI prints the table and the heat map draws."""

import importlib
import math

import numpy as np
import pytest

from eco_jax import cli, closed_loop, config, metrics, qp_smoother, studies
from eco_jax.data import io
from eco_jax.status import Status

from . import helpers

env = importlib.import_module("eco_jax.studies.envelope")  # studies.envelope is the function
DT, K = 0.5, 2
PAPER = {"yaw_rate": 0.95, "yaw_accel": 1.93, "lon_min": -4.05, "lon_max": 4.89, "jerk": 8.37}


def _sequence(plan, hist):
    """(L, 3) history, h_0 = origin, plan."""
    return np.concatenate([hist, np.zeros((1, 3)), plan])


def _fd(seq, dt=DT):
    """Independent finite differences: chord speed, yaw rate, lon accel, yaw accel, jerk."""
    v = np.linalg.norm(np.diff(seq[:, :2], axis=0), axis=-1) / dt
    w = np.diff(np.unwrap(seq[:, 2])) / dt
    a = np.diff(v) / dt
    return v, w, a, np.diff(w) / dt, np.diff(a) / dt


CELLS = [
    (8.0, 2.0, 0.0),
    (25.0, 1.5, 0.0),
    (12.0, 1.0, -2.0),
    (4.0, 3.5, 1.5),
    (30.0, 0.0, 1.5),
    (35.0, 0.5, 1.5),
]  # the last: a nearly straight arc (closed form near cancellation)


@pytest.mark.parametrize("cell", CELLS, ids=lambda c: "v{:g}_alat{:g}_alon{:g}".format(*c))
@pytest.mark.parametrize("n", [6, 8])
def test_arc_matches_its_grid_cell(cell, n):
    v, a_lat, a_lon = cell
    plan, hist = studies.arc_poses([v], [a_lat], [a_lon], n, K, DT)
    plan, hist = plan[0], hist[0]
    assert plan.shape == (n, 3) and hist.shape == (K, 3)
    seq = _sequence(plan, hist)
    t = DT * np.arange(-K, n + 1)
    # positions: quadrature of u(s) (cos w s, sin w s) from 0 to each t (independent of the
    # generator's closed form)
    w = a_lat / v
    for ti, pose in zip(t, seq, strict=True):
        s = np.linspace(0.0, ti, 20001)
        u = v + a_lon * s
        ref = [np.trapezoid(u * np.cos(w * s), s), np.trapezoid(u * np.sin(w * s), s)]
        np.testing.assert_allclose(pose[:2], ref, atol=1e-5)
        assert pose[2] == pytest.approx(w * ti, abs=1e-12)
    speed, yaw_rate, lon_accel, yaw_accel, jerk = _fd(seq)
    mid = v + a_lon * (t[1:] - DT / 2)  # arc length of each interval / dt
    chord = np.sinc(w * DT / (2 * np.pi))  # chord / arc length of a turn by w dt, a_lon = 0
    np.testing.assert_allclose(speed, mid * chord, rtol=1e-4)
    np.testing.assert_allclose(yaw_rate, w, atol=1e-12)
    # at the current pose: speed, lateral acceleration and yaw rate are the cell's
    v_now = 0.5 * (speed[K - 1] + speed[K]) / chord
    assert v_now == pytest.approx(v, rel=1e-4)
    assert v_now * yaw_rate[K] == pytest.approx(a_lat, rel=1e-4, abs=1e-12)
    np.testing.assert_allclose(lon_accel, a_lon * chord, atol=1e-3)
    np.testing.assert_allclose(yaw_accel, 0.0, atol=1e-9)
    np.testing.assert_allclose(jerk, 0.0, atol=1e-3)  # chord effects only, m/s^3


def test_every_feasible_arc_is_within_the_paper_limits_and_infeasible_ones_are_not():
    config = studies.EnvelopeConfig()
    for n in config.ns:
        cells = studies.arc_cells(config, n)
        size = len(config.speeds) * len(config.lat_accels) * len(config.lon_accels)
        assert cells["feasible"].shape == (size,)
        plans, hists = studies.arc_poses(
            cells["speed"], cells["lat_accel"], cells["lon_accel"], n, K, DT
        )
        for i in range(size):
            speed, yaw_rate, lon_accel, yaw_accel, jerk = _fd(_sequence(plans[i], hists[i]))
            within = (
                np.all(np.abs(yaw_rate) <= PAPER["yaw_rate"])
                and np.all(np.abs(yaw_accel) <= PAPER["yaw_accel"])
                and np.all((lon_accel >= PAPER["lon_min"]) & (lon_accel <= PAPER["lon_max"]))
                and np.all(np.abs(jerk) <= PAPER["jerk"])
            )
            v, a_lat, a_lon = cells["speed"][i], cells["lat_accel"][i], cells["lon_accel"][i]
            u = v + a_lon * DT * np.array([-K, n])  # the speed profile's ends
            expected = a_lat / v <= env.MAX_YAW_RATE and u.min() >= env.MIN_SPEED
            assert bool(cells["feasible"][i]) == expected
            if expected:
                assert within and speed.min() > 0.0, (v, a_lat, a_lon, n)
            elif a_lat / v > env.MAX_YAW_RATE:
                assert not within  # the yaw-rate bound is broken


def test_speed_bands_are_half_open():
    got = env.speed_band([0.0, 1.99, 2.0, 7.99, 8.0, 14.99, 15.0, 40.0])
    assert list(got) == ["0-2 m/s", "0-2 m/s", "2-8 m/s", "2-8 m/s", "8-15 m/s", "8-15 m/s",
                         ">=15 m/s", ">=15 m/s"]  # fmt: skip


TEST_LOGS = ("comma2k19_highway", "kitti_00", "nuscenes_scene-1077")  # 3 families, turns in 1077


@pytest.fixture(scope="module")
def log_args(tmp_path_factory):
    """CLI arguments naming the test's logs: three shared logs linked into a directory, or none
    (the bundled sample) when shared/ is absent."""
    if not helpers.SHARED_LOGS.is_dir():
        return []
    d = tmp_path_factory.mktemp("logs")
    for name in TEST_LOGS:
        (d / f"{name}.npz").symlink_to(helpers.SHARED_LOGS / f"{name}.npz")
    return ["--logs", str(d), "--pattern", "*.npz"]


@pytest.fixture(scope="module")
def quick(log_args):
    logs = io.load_logs(log_args[1], "*.npz") if log_args else io.load_sample()
    return logs, studies.envelope(logs, studies.EnvelopeConfig.quick())


def _window_count(log, n, config) -> int:
    """Windows of a log at stride dt whose future lies inside it (recount), capped per log."""
    t = np.asarray(log.times, float)
    span = t[-1] - n * config.eco.dt - t[0]
    count = int(math.floor(span / config.eco.dt + 1e-9)) + 1 if span >= 0 else 0
    return count if config.max_windows is None else min(count, config.max_windows)


@pytest.mark.slow
def test_perfect_arcs_have_input_deficit_zero(quick, x64):
    _, res = quick
    a = res.arrays
    arc = a["set"] == "arc"
    assert arc.sum() > 0 and np.all(a["deficit_before"][:, arc] == 0.0)
    cfg = studies.EnvelopeConfig.quick()
    assert arc.sum() == sum(int(studies.arc_cells(cfg, n)["feasible"].sum()) for n in cfg.ns)
    noisy = a["set"] == "noisy"
    assert noisy.sum() == arc.sum() * len(cfg.profiles) * cfg.samples
    # the grids put each perfect arc in its own cell
    g = a["grid_deficit_before"]
    assert g.shape == (len(a["variants"]), 1, 3, 3, 3)
    assert np.sum(np.isfinite(g[0])) == arc.sum()


@pytest.mark.slow
def test_recorded_split_is_exhaustive(quick, x64):
    logs, res = quick
    cfg = studies.EnvelopeConfig.quick()
    a = res.arrays
    rec = a["set"] == "recorded"
    assert rec.sum() == sum(_window_count(g, 6, cfg) for g in logs)
    for g in logs:
        assert np.sum(a["log"][rec] == g.name) == _window_count(g, 6, cfg)
    fine = [
        r for r in res.rows
        if r[0] == "recorded" and r[2] == "paper" and r[1].endswith(("turning", "straight"))
        and " m/s " in r[1]
    ]  # fmt: skip
    assert sum(r[3] for r in fine) == rec.sum()  # every window counted once
    hits = np.zeros(len(a["set"]), int)
    for r in fine:
        fam, band, turn = r[1].split(" ", 1)[0], r[1].split(" ", 1)[1].rsplit(" ", 1)[0], r[1]
        sel = rec & (a["family"] == fam) & (a["band"] == band)
        sel &= a["turning"] if turn.endswith("turning") else ~a["turning"]
        assert sel.sum() == r[3]
        hits += sel
    assert np.all(hits[rec] == 1) and np.all(hits[~rec] == 0)
    # turning = the heading leaves +-TURN_HEADING, recomputed from the windows
    for g in logs:
        w = studies.study_inputs([g], studies.StudyConfig(n=6, max_windows=cfg.max_windows))
        turning = np.abs(w.future[..., 2]).max(-1) >= closed_loop.TURN_HEADING
        np.testing.assert_array_equal(a["turning"][rec & (a["log"] == g.name)], turning)


def _recount_mask(a, st, group):
    sel = a["set"] == st
    speed = a["speed"]
    if st != "recorded":
        if st == "noisy":
            prof, group = group.split(" ", 1)
            sel &= a["profile"] == prof
        return sel & {"all": True, "v<=12": speed <= 12.0, "v>=15": speed >= 15.0}[group]
    if group == "all":
        return sel
    fam, _, rest = group.partition(" ")
    sel &= a["family"] == fam
    if rest.endswith("turning"):
        sel &= a["turning"]
    elif rest.endswith("straight"):
        sel &= ~a["turning"]
    band = rest.rsplit(" ", 1)[0] if " m/s" in rest else None
    return sel & (a["band"] == band) if band else sel


@pytest.mark.slow
def test_table_rows_equal_a_recount_from_the_per_plan_arrays(quick, x64):
    _, res = quick
    a = res.arrays
    names = list(a["variants"])
    assert names == list(studies.ENVELOPE_VARIANTS)
    assert names[:4] == list(env.ECO_VARIANTS) and names[-2:] == list(qp_smoother.PEERS)
    presets = [f"eco:{p}" for p in config.PRESETS if p not in env.ECO_VARIANTS]
    assert names[4:-2] == presets and "paper" in names  # the preset "paper" is that variant
    col = {c: i for i, c in enumerate(res.columns)}
    for row in res.rows:
        i = names.index(row[col["variant"]])
        sel = _recount_mask(a, row[col["set"]], row[col["group"]])
        before, after = a["deficit_before"][i, sel], a["deficit_after"][i, sel]
        worse = np.count_nonzero(after > before) / np.count_nonzero(sel)
        assert row[col["plans"]] == np.count_nonzero(sel)
        assert row[col["worse"]] == pytest.approx(worse, abs=1e-12)
        assert row[col["deficit_after"]] == pytest.approx(after.mean(), abs=1e-12)
        assert row[col["max_move_m"]] == pytest.approx(a["moved"][i, sel].max(), abs=1e-12)
        assert row[col["reverted"]] == np.count_nonzero(a["status"][i, sel] == env.HARMFUL)
        assert row[col["dade_m"]] == pytest.approx(a["dade"][i, sel].mean(), abs=1e-12)
        assert row[col["ade_m"]] == pytest.approx(a["ade"][i, sel].mean(), abs=1e-12)
        assert row[col["ms_per_plan"]] == a["ms_per_plan"][i]
    assert {r[0] for r in res.rows} == {"arc", "noisy", "recorded"}
    # a good plan is its own reference: dADE is the refined plan's ADE, between 0 and the max move
    good = a["set"] != "noisy"
    assert np.all(a["dade"][:, good] >= -1e-12)
    assert np.all(a["dade"][:, good] <= a["moved"][:, good] + 1e-12)
    # and so its ADE is its dADE; a noisy arc's truth is the perfect arc
    np.testing.assert_array_equal(a["ade"][:, good], a["dade"][:, good])
    assert np.all(a["ade"] >= 0) and np.all(np.isfinite(a["ms_per_plan"]))
    assert np.all(a["ms_per_plan"] > 0)


@pytest.mark.slow
def test_qp_variants_are_qp_smoother_smooth_on_the_same_plans(quick, x64):
    logs, res = quick
    a = res.arrays
    names = list(a["variants"])
    cfg = studies.EnvelopeConfig.quick()
    batches, _ = env._inputs(logs, cfg)
    ((plans, hist, mask, truth),) = batches.values()  # quick: one N
    plans, truth = np.asarray(plans), np.asarray(truth)
    for name, qp in qp_smoother.PEERS.items():
        i = names.index(name)
        x = np.asarray(qp_smoother.smooth(plans, config=qp, dt=cfg.eco.dt))
        ade = np.linalg.norm(x[..., :2] - truth[..., :2], axis=-1).mean(-1)
        ade0 = np.linalg.norm(plans[..., :2] - truth[..., :2], axis=-1).mean(-1)
        moved = np.linalg.norm(x[..., :2] - plans[..., :2], axis=-1).max(-1)
        np.testing.assert_allclose(a["ade"][i], ade, atol=1e-12)
        np.testing.assert_allclose(a["dade"][i], ade - ade0, atol=1e-12)
        np.testing.assert_allclose(a["moved"][i], moved, atol=1e-12)
        d = metrics.deficit(x, hist, mask, cfg.eco.dt, cfg.eco.limits)
        np.testing.assert_allclose(a["deficit_after"][i], d, atol=1e-12)
        np.testing.assert_array_equal(a["status"][i], Status.CONVERGED)  # nothing reverted
        if qp.pinned:
            np.testing.assert_array_equal(x[..., -1, :2], plans[..., -1, :2])
    col = {c: j for j, c in enumerate(res.columns)}
    qp_rows = [r for r in res.rows if r[col["variant"]] in qp_smoother.PEERS]
    assert qp_rows and all(r[col["reverted"]] == 0 for r in qp_rows)


@pytest.mark.slow
def test_guard_reverts_exactly_the_plans_the_paper_objective_made_worse(quick, x64):
    _, res = quick
    a = res.arrays
    names = list(a["variants"])
    paper, guard = names.index("paper"), names.index("paper+guard")
    reverted = a["status"][guard] == env.HARMFUL
    np.testing.assert_array_equal(reverted, a["worse"][paper])
    assert reverted.any() and not a["worse"][guard].any()
    np.testing.assert_array_equal(a["moved"][guard][reverted], 0.0)  # the input, unchanged


@pytest.mark.slow
def test_cli_study_envelope_quick_prints_the_table(quick, log_args, x64, capsys):
    assert cli.main(["study", "envelope", "--quick", *log_args]) == 0  # compiled by `quick`
    out = capsys.readouterr().out
    assert "eco-jax envelope" in out and "deficit_before" in out and "max_move_m" in out
    for name in studies.ENVELOPE_VARIANTS:
        assert f" {name} " in out
    assert "feasible perfect arcs get a deficit" in out


@pytest.mark.slow
def test_envelope_figure_has_one_panel_per_variant_and_score(quick, x64):
    pytest.importorskip("matplotlib")
    from eco_jax.plotting import envelope as plotting_envelope

    _, res = quick
    fig = plotting_envelope.envelope_figure(res)
    v = len(res.arrays["variants"])
    panels = [ax for ax in fig.axes if ax.get_title()]
    assert len(panels) == v * len(plotting_envelope.DEFAULT_SCORES)
    fig = plotting_envelope.envelope_figure(res, scores=("moved",), n=6, lon_accel=0.0)
    assert len([ax for ax in fig.axes if ax.get_title()]) == v
