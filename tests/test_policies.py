"""Tests of eco_jax.policies: features, the scene split, training, checkpoints, plans."""

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eco_jax.data import io
from eco_jax.data.logs import history_from_log
from eco_jax.policies import checkpoint, features, fit, models, plans, report


def _atol() -> float:
    """m: world coordinates reach ~1 km, which float32 (``--dtype float32``) rounds to ~1e-4 m."""
    return 1e-5 if jax.config.jax_enable_x64 else 5e-3


SHARED_LOGS = Path(os.environ.get("ECO_JAX_SHARED_LOGS", "/work/shared/data/driving_logs"))


@pytest.fixture(scope="module")
def sample():
    return io.load_sample()


@pytest.fixture(scope="module")
def tiny_windows(sample):
    """Windows of one bundled log, split disabled (a tiny training set for unit tests)."""
    return features.training_windows(sample[:1], n=6, dt=0.5, stride=0.5, exclude=())


def _straight_log(name="nuscenes_scene-9999", agents=((5.0, 0.5), (12.0, -3.0))):
    """A synthetic log: ego at 5 m/s along +x, parked agents at the given (x, y)."""
    t = np.arange(0.0, 8.0 + 1e-9, 0.1)
    ego = np.stack([5.0 * t, np.zeros_like(t), np.zeros_like(t)], -1)
    ap = np.stack([np.broadcast_to(np.array([x, y, 0.3]), (len(t), 3)) for x, y in agents])
    av = np.ones(ap.shape[:2], bool)
    size = np.tile(np.array([[4.5, 2.0]]), (len(agents), 1))
    return io.Log(name, t, ego, np.ones(len(t), bool), ap, av, size, {})


@pytest.mark.slow
def test_score_has_a_row_per_method_equal_to_its_plans(sample):
    """score(): the QP rows are ``qp_smoother.smooth`` of the same plans, the ECO rows refine's,
    one row per preset; ADE / FDE / minADE recomputed in numpy; rows in COLUMNS order."""
    from eco_jax import qp_smoother, refine
    from eco_jax.config import DEFAULT, PRESETS

    inputs = report.eval_inputs(sample[:1], k=2, n=6, dt=0.5, max_windows=4)
    rng = np.random.default_rng(0)
    fut = inputs.future[:, None]
    p = fut + rng.normal(0.0, [0.5, 0.4, 0.05], (4, 2, 6, 3))  # (W, S, N, 3) noisy futures
    got = report.score(p, inputs)
    methods = ["eco", *(f"eco:{name}" for name in PRESETS), *qp_smoother.PEERS]
    assert list(got["smoothed"]) == methods
    with jax.enable_x64(True):
        for name, qp in qp_smoother.PEERS.items():
            want = np.asarray(qp_smoother.smooth(jnp.asarray(p), config=qp, dt=0.5))
            np.testing.assert_array_equal(got["smoothed"][name], want)
            assert np.abs(want - p).max() > 1e-2
        h = np.broadcast_to(inputs.history[:, None], (4, 2, 2, 3))
        m = np.broadcast_to(inputs.history_mask[:, None], (4, 2, 2))
        configs = {"eco": DEFAULT} | {f"eco:{n}": preset for n, preset in PRESETS.items()}
        for name, cfg in configs.items():
            want = np.asarray(refine(jnp.asarray(p), h, m, config=cfg).poses)
            np.testing.assert_allclose(got["smoothed"][name], want, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(got["refined"], got["smoothed"]["eco"])
    for name in ("raw", *methods):
        q = p if name == "raw" else got["smoothed"][name]
        tag = "" if name == "raw" else "_" + name
        err = np.linalg.norm(q[..., :2] - fut[..., :2], axis=-1)  # (W, S, N)
        assert got["ade" + tag] == pytest.approx(err.mean(), rel=1e-12)
        assert got["fde" + tag] == pytest.approx(err[..., -1].mean(), rel=1e-12)
        assert got["min_ade" + tag] == pytest.approx(err.mean(-1).min(1).mean(), rel=1e-12)
        ms = got["ms_per_plan" + tag]
        assert np.isnan(ms) if name == "raw" else (np.isfinite(ms) and ms > 0)
    assert got["ade_autoware_qp"] != got["ade_eco"] != got["ade"]
    rows = report.report_rows("noisy", got, methods)
    assert [r[:2] for r in rows] == [("noisy", m) for m in ("raw", *methods)]
    assert all(len(r) == len(report.COLUMNS) for r in rows)
    assert rows[-1][report.COLUMNS.index("ade_m")] == got["ade_autoware_qp_pinned"]
    text = report.format_report(rows).splitlines()
    assert text[0].split() == ["policy", *report.COLUMNS[1:]]
    assert [ln.split()[1] for ln in text if ln.startswith("noisy ")] == ["raw", *methods]
    assert text[2].split()[-1] == "-"  # raw plans: no method time


def test_history_features_match_data_logs(sample):
    """The policies' numpy history equals data.logs.history_from_log (the studies' one)."""
    log = sample[0]
    t = np.array([0.3, 1.0, 4.2, 10.0])
    h, m = features._history(log.times, log.ego_pose, t, 4, 0.5)
    for i, ti in enumerate(t):
        ref, ref_m = history_from_log(log.times, log.ego_pose, float(ti), K=4, dt=0.5)
        np.testing.assert_array_equal(m[i], np.asarray(ref_m))
        np.testing.assert_allclose(h[i], np.asarray(ref), atol=_atol())


def test_agent_features_nearest_first_and_never_self():
    log = _straight_log()
    f = features.state_features(log, np.array([0.0]), np.zeros((1, 3)), k=2, a=3, dt=0.5)
    assert f.shape == (1, features.feature_dim(2, 3))
    agents = f[0, 5 * 2 + 1 :].reshape(3, features.AGENT_DIM)
    np.testing.assert_allclose(agents[0, :2], [5.0, 0.5])  # nearest first
    np.testing.assert_allclose(agents[1, :2], [12.0, -3.0])
    np.testing.assert_allclose(agents[:2, 4:6], [[4.5, 2.0], [4.5, 2.0]])
    np.testing.assert_array_equal(agents[:, -1], [1.0, 1.0, 0.0])  # third slot is empty
    # agent 1 as the ego: the recording vehicle (entity 0) is context, agent 1 itself is not
    win = features.log_windows(log, n=6, dt=0.5, stride=1.0, k=2, a=3)
    assert len(win.features) > 0
    present = win.features[:, 5 * 2 + 1 :].reshape(-1, 3, features.AGENT_DIM)[..., -1]
    assert present.sum(axis=1).max() == 2  # at most the 2 others, never itself


def test_scene_split_never_leaks(sample):
    # the bundled sample is exactly the evaluation split: nothing is left to train on
    with pytest.raises(ValueError, match="logs: every log is an excluded"):
        features.training_windows(sample, n=6, dt=0.5, stride=0.5)
    train_log = _straight_log()
    win = features.training_windows([*sample, train_log], n=6, dt=0.5, stride=0.5)
    assert set(win.scene) == {train_log.name}
    assert not any(features.is_eval_log(s) for s in win.scene)
    assert all(features.is_eval_log(log.name) for log in sample)
    with pytest.raises(ValueError, match="not evaluation scenes"):
        report.eval_inputs([train_log], k=2, n=6, dt=0.5)
    for name in checkpoint.SHIPPED:  # the shipped checkpoints record what they trained on
        meta = checkpoint.checkpoint_meta(checkpoint.shipped_path(name))
        assert meta["logs"] and not any(features.is_eval_log(s) for s in meta["logs"])


@pytest.mark.parametrize("family", models.FAMILIES)
def test_tiny_model_trains_and_loss_falls(tiny_windows, family):
    cfg = models.PolicyConfig(family, hidden=(32,), steps=200, batch=64, lr=3e-3)
    res = fit.train(cfg, tiny_windows)
    assert res.losses.shape == (200,) and np.isfinite(res.losses).all()
    assert res.losses[-20:].mean() < 0.7 * res.losses[:20].mean()
    assert res.policy.fingerprint == fit.fingerprint(tiny_windows)


def test_checkpoint_round_trip(tiny_windows, tmp_path):
    cfg = models.PolicyConfig("flow", hidden=(8, 8), steps=3, batch=16)
    pol = fit.train(cfg, tiny_windows).policy
    path = checkpoint.save_checkpoint(tmp_path / "p.npz", pol, {"note": "x"})
    back = checkpoint.load_checkpoint(path)
    assert back.config == cfg and back.fingerprint == pol.fingerprint
    assert checkpoint.checkpoint_meta(path) == {"note": "x"}
    for a, b in zip(jax.tree.leaves(pol.params), jax.tree.leaves(back.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(pol.norm, back.norm, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    key = jax.random.key(1)
    f = tiny_windows.features[:3]
    np.testing.assert_array_equal(
        np.asarray(fit.predict(pol, f, key, samples=2, steps=3)),
        np.asarray(fit.predict(back, f, key, samples=2, steps=3)),
    )
    # the fingerprint sees the data: one changed future changes it
    other = tiny_windows._replace(
        future=tiny_windows.future + np.eye(1, len(tiny_windows.future)).T[:, :, None]
    )
    assert fit.fingerprint(other) != pol.fingerprint


def test_checkpoint_version_and_missing_key_errors(tiny_windows, tmp_path):
    pol = fit.train(models.PolicyConfig("mlp", hidden=(4,), steps=1), tiny_windows).policy
    path = checkpoint.save_checkpoint(tmp_path / "p.npz", pol)
    with np.load(path) as d:
        arrays = dict(d)
    np.savez(tmp_path / "v99.npz", **{**arrays, "format_version": np.asarray(99)})
    with pytest.raises(ValueError, match="format_version 99, this eco_jax reads version 1"):
        checkpoint.load_checkpoint(tmp_path / "v99.npz")
    del arrays["fingerprint"]
    np.savez(tmp_path / "nofp.npz", **arrays)
    with pytest.raises(ValueError, match="missing key 'fingerprint'"):
        checkpoint.load_checkpoint(tmp_path / "nofp.npz")
    with pytest.raises(ValueError, match="family must be one of"):
        models.PolicyConfig("gan")


@pytest.mark.parametrize("steps", [1, 2, 5, 20])
def test_flow_sampler_shape(steps):
    cfg = models.PolicyConfig("flow", hidden=(8,), n=4)
    params = models.init_params(jax.random.key(0), cfg, 7)
    c = jnp.zeros((3, 7), jnp.float32)
    y = models.sample_flow(params, c, jax.random.key(1), samples=5, steps=steps)
    assert y.shape == (3, 5, 12) and bool(jnp.isfinite(y).all())
    assert float(jnp.std(y[:, :, 0], axis=1).min()) > 0  # samples differ


def test_flow_sampler_rejects_zero_steps():
    cfg = models.PolicyConfig("flow", hidden=(8,), n=4)
    params = models.init_params(jax.random.key(0), cfg, 7)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        models.sample_flow(params, jnp.zeros((1, 7)), jax.random.key(1), samples=1, steps=0)


def test_shipped_checkpoints_give_finite_plans(sample):
    from eco_jax import studies

    assert plans.LOG_TIME_OFFSET == studies.paper._LOG_TIME_OFFSET
    total = sum(checkpoint.shipped_path(n).stat().st_size for n in checkpoint.SHIPPED)
    assert total < 4 << 20  # a few MB at most
    inputs = studies.study_inputs(sample, studies.StudyConfig(max_windows=None))
    keep = np.linspace(0, len(inputs.t_now) - 1, 6).astype(int)  # windows of every log
    inputs = inputs._replace(**{f: getattr(inputs, f)[keep] for f in inputs._fields})
    for name in ("mlp", "mlp_small", "flow@2", "flow_small@5"):
        p = plans.plans_for(inputs, name, logs=sample, key=jax.random.key(0), samples=3, dt=0.5)
        assert p.shape == (6, 3, 6, 3) and np.isfinite(p).all()
        spread = np.std(p, axis=1).max()
        assert (spread == 0) if name.startswith("mlp") else (spread > 0)
        assert np.all(np.abs(p[..., 2]) <= np.pi)
    # the full MLP is a real planner: closer to the recorded future than standing still
    p = plans.plans_for(inputs, "mlp", logs=sample, key=jax.random.key(0), samples=1)
    err = np.linalg.norm(p[:, 0, :, :2] - inputs.future[..., :2], axis=-1).mean()
    still = np.linalg.norm(inputs.future[..., :2], axis=-1).mean()
    assert err < 0.5 * still


def test_plans_for_checks_names_and_shapes(sample):
    from eco_jax import studies

    inputs = studies.study_inputs(sample[:1], studies.StudyConfig(max_windows=2, n=5))
    with pytest.raises(ValueError, match="windows have N = 5"):
        plans.plans_for(inputs, "mlp", logs=sample[:1], key=jax.random.key(0), samples=1)
    with pytest.raises(ValueError, match="steps after '@'"):
        plans.parse_name("flow@x")
    assert plans.parse_name("flow@5") == ("flow", 5)
    with pytest.raises(ValueError, match="policy must be one of"):
        checkpoint.load_policy("no_such_policy")


@pytest.mark.skipif(not SHARED_LOGS.is_dir(), reason="shared driving logs not present")
def test_shipped_fingerprint_matches_the_shared_logs():
    logs = io.load_logs(SHARED_LOGS)
    cfg = checkpoint.PRESETS["mlp"]
    win = features.training_windows(logs, n=cfg.n, dt=cfg.dt, stride=cfg.stride)
    assert checkpoint.load_policy("mlp").fingerprint == fit.fingerprint(win)


def test_closed_loop_features_match_numpy_reference(sample):
    """The jit-able closed-loop features equal ``features.state_features`` on logged states."""
    from eco_jax import closed_loop
    from eco_jax.data.logs import interpolate_poses
    from eco_jax.policies import loop

    log = sample[2]
    scene = closed_loop.scene_from_log(log)
    pol = checkpoint.load_policy("mlp_small")
    t = np.array([0.5, 6.0, 12.3])
    origin = np.asarray(interpolate_poses(log.times, log.ego_pose, t)[0])
    ref = features.state_features(log, t, origin, dt=0.5)
    for i in range(len(t)):
        got = loop.features_at(
            pol, jnp.asarray(origin[i]), jnp.asarray(t[i]), log.times, log.ego_pose, scene
        )
        np.testing.assert_allclose(np.asarray(got), ref[i], atol=_atol())
    plan = jax.jit(loop.closed_loop_policy(pol))(
        jax.random.key(0), jnp.asarray(origin[1]), jnp.asarray(t[1]), log.times, log.ego_pose, scene
    )
    assert plan.shape == (6, 3) and bool(jnp.isfinite(plan).all())


def test_studies_take_learned_plans_of_the_right_shape(sample):
    from eco_jax import studies

    inputs = studies.study_inputs(sample[:1], studies.StudyConfig(max_windows=3))
    with pytest.raises(ValueError, match="plans must be"):
        studies.multi_sample(inputs, studies.StudyConfig(), plans=np.zeros((3, 2, 5, 3)))


def test_train_policy_command_writes_a_loadable_checkpoint(tmp_path, capsys):
    import argparse
    import shutil

    from eco_jax.policies import cli

    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(io.sample_paths()[0], logs / "nuscenes_scene-0061.npz")  # held out: skipped
    shutil.copy(io.sample_paths()[1], logs / "renamed_train_log.npz")
    parser = argparse.ArgumentParser()
    cli.add_parser(parser.add_subparsers())
    out = tmp_path / "p.npz"
    args = parser.parse_args(
        ["train-policy", "--logs", str(logs), "--family", "mlp", "--hidden", "8",
         "--steps", "5", "--out", str(out)]
    )  # fmt: skip
    assert args.func(args) == 0
    pol = checkpoint.load_checkpoint(out)
    assert pol.config.hidden == (8,) and pol.config.steps == 5
    meta = checkpoint.checkpoint_meta(out)
    assert meta["logs"] == ["renamed_train_log"] and "train-policy" in capsys.readouterr().out


def test_study_plans_option(sample):
    import argparse

    from eco_jax import studies
    from eco_jax.policies import cli

    config = studies.StudyConfig(max_windows=4, samples=2)
    inputs = studies.study_inputs(sample, config)

    def args(spec):
        return argparse.Namespace(plans=spec, logs=None, pattern="*.npz", seed=0)

    assert cli.study_plans(args("emulated"), "samples", inputs, config) is None
    arms = cli.study_plans(args("mlp,flow_small@2"), "law", inputs, config)
    assert list(arms) == ["mlp", "flow_small@2"]
    assert all(v.shape == (4, 2, 6, 3) for v in arms.values())
    with pytest.raises(SystemExit, match="one policy only"):
        cli.study_plans(args("mlp,flow@2"), "boundary", inputs, config)


@pytest.mark.slow
def test_studies_given_the_emulated_plans_match_the_default(sample):
    """`plans=` is the only new path: given the emulator's own plans, the table is identical."""
    from eco_jax import studies
    from eco_jax.refine import precision
    from eco_jax.studies import paper

    config = studies.StudyConfig(max_windows=4, samples=2)
    inputs = studies.study_inputs(sample[:1], config)
    with precision(config.eco.dtype):
        emulated = np.asarray(
            paper._emulate(inputs, config, paper.emulate.PROFILES[config.profile])
        )
    default = studies.multi_sample(inputs, config)
    given = studies.multi_sample(inputs, config, plans=emulated)
    assert default.rows == given.rows
