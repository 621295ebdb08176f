"""The paper's studies, each one compiled call over (weights or variants) x plans x samples.

Notation (W windows of real logs, S emulated samples per window, N waypoints, G grid cells)

    plans     x0 (W, S, N, 3): ``emulate`` profile samples around each recorded future g (W, N, 3)
    refined   x* = ECO(x0; w, boundary), via ``refine`` (or the same solver on stacked Problems)
    deficit   mean over plans of ``metrics.deficit`` (limits "paper" unless configured)
    COM       mean over plans of ``metrics.hugsim_comfort`` (limits "hugsim")
    dADE/dFDE mean paired change against g (metres, negative = closer to the recorded future)

Studies (ECO paper):

    ``weight_sweep``       grid over (w_s, w_c, w_d): deficit, dADE/dFDE, COM, objective, iterations
    ``multi_sample``       Fig. 3b: per-index violation rate of one sample, of the per-index mean of
                           the S samples, and of one sample after ECO
    ``boundary_ablation``  Table II: the four (start, end) variants, stacked as masks, one solve
    ``operator_ladder``    Fig. 6: ``operators`` and Autoware's QP smoother vs ECO and its presets
                           (``peers``), ADE and time per plan beside each
    ``deficit_law``        Fig. 5: base deficit vs improvement across ``emulate.PROFILES``, Spearman

Every study returns a ``StudyResult``: numpy arrays, a tidy table (one row per cell / variant /
index / profile), ``dataclasses.asdict(config)`` and the weights grid, so any table can be rebuilt.
The emulated plans are an emulation of policies' sampling noise (``emulate``), not policy outputs.
"""

import dataclasses
import functools
import itertools
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import emulate, metrics, operators, solvers
from .._types import ArrayLike
from ..boundary import ENDS, STARTS, Boundary, make_problem
from ..config import RefineConfig
from ..control import burden
from ..cost import Weights
from ..data.logs import windows_from_log
from ..refine import precision, refine
from ..trajectory import DEFAULT_DT
from . import peers
from .correlation import spearman
from .timing import warm_ms_per_plan

if TYPE_CHECKING:  # for annotations only: no import at run time
    from collections.abc import Sequence

    from ..data.io import Log

PAPER_WEIGHTS = Weights(3.0, 8.0, 0.05)
SWEEP_FACTORS = (1.0 / 3.0, 1.0, 3.0)  # x each paper weight
SWEEP_FREEZE_WD = (0.5, 1.0, 5.0)  # w_d values where deviation freezes the plan
PAPER_ORDER = (  # the paper's closed-loop ordering of the boundary variants, best first
    ("history", "pinned"),
    ("first_waypoint", "pinned"),
    ("history", "free"),
    ("first_waypoint", "free"),
)
LAW_PROFILES = ("regression_like", "uniad_like", "steps_20", "vavam_like", "steps_5", "steps_2")
ENSEMBLE_DEPTH = 4  # plans per temporal ensemble (the current one and 3 earlier)
_LOG_TIME_OFFSET = 1e6  # s: separates the logs' clocks so windows of two logs never overlap


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """Static settings shared by the studies (changing one may recompile).

    Attributes:
        n: plan waypoints N.
        k: history poses K.
        stride: seconds between windows (= the ECO period, so that consecutive plans overlap).
        samples: S, emulated plans per window.
        seed: the emulator's ``jax.random.key(seed)``.
        profile: name in ``emulate.PROFILES``.
        max_windows: keep the first windows only (None: all).
        com_limits: HUGSIM COM limits preset.
        eco: the ECO options (``RefineConfig``): its ``dt`` is the waypoint period, its
            ``limits`` those of the deficit, its ``dtype`` that of the whole study ("float64" or
            "float32"); its weights are the studies' argument. The boundary ablation runs its
            own solves, unguarded.
    """

    n: int = 6
    k: int = 2
    stride: float = DEFAULT_DT
    samples: int = 8
    seed: int = 0
    profile: str = "vavam_like"
    max_windows: int | None = None
    com_limits: str = "hugsim"
    eco: RefineConfig = RefineConfig()


class StudyInputs(NamedTuple):
    """Windows of real logs (numpy).

    Attributes:
        history: (W, K, 3) executed poses, each window's ego frame.
        history_mask: (W, K) bool.
        future: (W, N, 3) recorded futures (ground truth).
        origin: (W, 3) world pose of each window's ego frame.
        t_now: (W,) s, window times, logs separated by ``_LOG_TIME_OFFSET``.
    """

    history: np.ndarray
    history_mask: np.ndarray
    future: np.ndarray
    origin: np.ndarray
    t_now: np.ndarray


class StudyResult(NamedTuple):
    """A study's output.

    Attributes:
        name: the study.
        columns: table column names.
        rows: table rows (tuples of Python scalars / strings).
        arrays: named numpy arrays (per plan or per cell) from which the table is computed.
        config: ``dataclasses.asdict(config)``.
        weights: the weights grid, {"w_s": (G,), "w_c": (G,), "w_d": (G,)} numpy arrays.
        notes: one-line findings (orderings, correlations), for printing.
    """

    name: str
    columns: tuple
    rows: list
    arrays: dict
    config: dict
    weights: dict
    notes: tuple = ()


def study_inputs(logs: "Sequence[Log]", config: StudyConfig = StudyConfig()) -> StudyInputs:
    """Cut (history, future) windows from loaded logs (``data.io.load_sample()`` etc.).

    Args:
        logs: sequence of ``data.io.Log`` (times, ego_pose, ...).
        config: window settings (n, k, dt, stride, max_windows).

    Returns:
        StudyInputs with W windows, in float64.
    """
    parts = []
    with precision("float64"):
        for j, log in enumerate(logs):
            w = windows_from_log(
                log.times,
                log.ego_pose,
                K=config.k,
                N=config.n,
                dt=config.eco.dt,
                stride=config.stride,
            )
            t = np.asarray(w.t_now, float) + j * _LOG_TIME_OFFSET
            parts.append((w.history, w.history_mask, w.future, w.origin, t))
    cat = [np.concatenate([np.asarray(p[i]) for p in parts]) for i in range(5)]
    if config.max_windows is not None:
        cat = [c[: config.max_windows] for c in cat]
    return StudyInputs(*cat)


def _emulate(inputs: StudyInputs, config: StudyConfig, profile: emulate.EmulatorProfile):
    return emulate.emulate_batch(
        jax.random.key(config.seed),
        jnp.asarray(inputs.future, config.eco.dtype),
        config.samples,
        profile,
        dt=config.eco.dt,
    )


def _plans(inputs: StudyInputs, config: StudyConfig, plans):
    """The studied plans (W, S, N, 3): emulated (`plans` None, the default) or given.

    `plans` is an array of learned plans (``policies.plans_for(inputs, name, ...)``), checked
    against the windows and cast to ``config.eco.dtype``.
    """
    if plans is None:
        return _emulate(inputs, config, emulate.PROFILES[config.profile])
    plans = jnp.asarray(plans, config.eco.dtype)
    w, n = np.shape(inputs.future)[:2]
    if plans.ndim != 4 or plans.shape[0] != w or plans.shape[2:] != (n, 3):
        raise ValueError(f"plans must be (W={w}, S, N={n}, 3), got {plans.shape}")
    return plans


def _broadcast(inputs: StudyInputs, shape: tuple, dtype):
    """History and mask broadcast to `shape` + (K, ...); `shape` ends with (W, S)."""
    k = inputs.history.shape[1]
    lead = (1,) * (len(shape) - 2)
    h = jnp.asarray(inputs.history, dtype).reshape(lead + (-1, 1, k, 3))
    m = jnp.asarray(inputs.history_mask).reshape(lead + (-1, 1, k))
    return jnp.broadcast_to(h, shape + (k, 3)), jnp.broadcast_to(m, shape + (k,))


def _scores(raw, refined, history, mask, future, config: StudyConfig) -> dict:
    """Per-plan metrics (arrays of the plans' batch shape) for raw and refined plans."""
    g = jnp.broadcast_to(jnp.asarray(future, raw.dtype)[:, None], raw.shape)
    return {
        "deficit_before": metrics.deficit(raw, history, mask, config.eco.dt, config.eco.limits),
        "deficit_after": metrics.deficit(refined, history, mask, config.eco.dt, config.eco.limits),
        "com_before": metrics.hugsim_comfort(raw, config.com_limits, config.eco.dt),
        "com_after": metrics.hugsim_comfort(refined, config.com_limits, config.eco.dt),
        "dade": metrics.delta_ade(refined, raw, g),
        "dfde": metrics.delta_fde(refined, raw, g),
    }


def _np(tree) -> dict:
    return {k: np.asarray(v) for k, v in tree.items()}


def default_grid() -> Weights:
    """The sweep's default grid: every paper weight x {1/3, 1, 3} (27 cells), then w_d in
    {0.5, 1, 5} at the paper's w_s, w_c (3 cells); (G,) leaves, G = 30."""
    cells = [
        (PAPER_WEIGHTS.w_s * a, PAPER_WEIGHTS.w_c * b, PAPER_WEIGHTS.w_d * c)
        for a, b, c in itertools.product(SWEEP_FACTORS, repeat=3)
    ]
    cells += [(PAPER_WEIGHTS.w_s, PAPER_WEIGHTS.w_c, wd) for wd in SWEEP_FREEZE_WD]
    return Weights(*(np.array(c) for c in zip(*cells, strict=True)))


def product_grid(w_s, w_c, w_d) -> Weights:
    """Every combination of the given values (a full-factorial grid); (G,) leaves."""
    cells = list(itertools.product(np.atleast_1d(w_s), np.atleast_1d(w_c), np.atleast_1d(w_d)))
    return Weights(*(np.array(c, float) for c in zip(*cells, strict=True)))


def weight_sweep(
    inputs: StudyInputs,
    config: StudyConfig = StudyConfig(),
    grid: Weights | None = None,
    *,
    plans: ArrayLike | None = None,
) -> StudyResult:
    """ECO over a weights grid x windows x samples, in one ``refine`` call.

    Args:
        inputs: windows (``study_inputs``).
        config: settings.
        grid: (G,) leaves; None for ``default_grid()``.
        plans: None (default: ``emulate`` samples of ``config.profile``) or (W, S, N, 3)
            plans to study instead, e.g. a learned policy's (``policies.plans_for``).

    Returns:
        StudyResult with one row per cell: weights, deficit after, COM after, dADE, dFDE, mean
        objective, median iterations, and max |x* - x0| (m, how far ECO moved the plans);
        arrays of shape (G, W, S).
    """
    grid = default_grid() if grid is None else Weights(*(np.asarray(v, float) for v in grid))
    g = len(grid.w_s)
    with precision(config.eco.dtype):
        plans = _plans(inputs, config, plans)
        shape = (g,) + plans.shape[:2]
        x0 = jnp.broadcast_to(plans, shape + plans.shape[2:])
        h, m = _broadcast(inputs, shape, plans.dtype)
        w = Weights(
            *(jnp.broadcast_to(jnp.asarray(v, plans.dtype)[:, None, None], shape) for v in grid)
        )
        res = refine(
            x0, h, m, config=config.eco, weights=w,
        )  # fmt: skip
        arrays = _np(_scores(x0, res.poses, h, m, inputs.future, config))
        moved = jnp.max(jnp.linalg.norm(res.poses[..., :2] - x0[..., :2], axis=-1), axis=-1)
    arrays.update(
        objective=np.asarray(res.objective),
        iterations=np.asarray(res.iterations),
        moved=np.asarray(moved),
    )
    columns = ("w_s", "w_c", "w_d", "deficit", "com", "dade_m", "dfde_m", "objective", "iters")
    columns += ("max_move_m",)
    rows = [("base", "", "", _mean(arrays["deficit_before"]), _mean(arrays["com_before"]))]
    rows[0] += (0.0, 0.0, "", "", 0.0)
    for i in range(g):
        rows.append(
            (float(grid.w_s[i]), float(grid.w_c[i]), float(grid.w_d[i]))
            + tuple(_mean(arrays[k][i]) for k in ("deficit_after", "com_after", "dade", "dfde"))
            + (_mean(arrays["objective"][i]), float(np.median(arrays["iterations"][i])))
            + (_mean(arrays["moved"][i]),)
        )
    return StudyResult(
        "sweep", columns, rows, arrays, dataclasses.asdict(config), weight_grid(grid)
    )


def _mean(a) -> float:
    return float(np.mean(a))


def weight_grid(w: Weights) -> dict:
    return {k: np.atleast_1d(np.asarray(v, float)) for k, v in zip(Weights._fields, w, strict=True)}


def multi_sample(
    inputs: StudyInputs,
    config: StudyConfig = StudyConfig(),
    weights: Weights = PAPER_WEIGHTS,
    *,
    plans: ArrayLike | None = None,
) -> StudyResult:
    """Per-index violation rates: one sample, the per-index mean of S samples, one after ECO.

    "One sample" is averaged over the S samples (the expected single-sample rate); ECO refines
    every sample in one ``refine`` call.

    Args:
        inputs: windows (``study_inputs``).
        config: settings.
        weights: ECO's weights (default the paper's).
        plans: None (default: ``emulate`` samples of ``config.profile``) or (W, S, N, 3)
            plans to study instead, e.g. a learned policy's (``policies.plans_for``).

    Returns:
        StudyResult with one row per horizon index (and a row "all"); arrays ``single``,
        ``mean``, ``eco`` of shape (N,).
    """
    with precision(config.eco.dtype):
        plans = _plans(inputs, config, plans)
        h, m = _broadcast(inputs, plans.shape[:2], plans.dtype)
        res = refine(plans, h, m, config=config.eco, weights=weights)
        lim = config.eco.limits
        single = metrics.violations(plans, h, m, config.eco.dt, lim).any
        mean = metrics.violations(
            metrics.mean_plan(plans), h[:, 0], m[:, 0], config.eco.dt, lim
        ).any
        eco = metrics.violations(res.poses, h, m, config.eco.dt, lim).any
        arrays = {
            "single": np.asarray(metrics.violation_profile(single)),
            "mean": np.asarray(metrics.violation_profile(mean)),
            "eco": np.asarray(metrics.violation_profile(eco)),
        }
    rows = [(i, *(float(arrays[k][i]) for k in ("single", "mean", "eco"))) for i in range(config.n)]
    rows.append(("all", *(float(np.mean(arrays[k])) for k in ("single", "mean", "eco"))))
    return StudyResult(
        "samples", ("index", "single", "mean_of_S", "eco"), rows, arrays,
        dataclasses.asdict(config), weight_grid(weights),
    )  # fmt: skip


@functools.partial(jax.jit, static_argnames=("config", "turn"))
def _solve_variants(plans, history, mask, weights, dt, config, turn="paper"):
    """All four boundary variants of every plan as stacked masks, one compiled solve."""
    variants = [Boundary(s, e) for s in STARTS for e in ENDS]
    problems = [
        jax.vmap(lambda r, hh, mm, b=b: make_problem(r, hh, mm, b, dt=dt))(plans, history, mask)
        for b in variants
    ]
    stacked = jax.tree.map(lambda *xs: jnp.concatenate(xs), *problems)
    w = Weights(
        *(jnp.broadcast_to(jnp.asarray(v, plans.dtype), stacked.ref.shape[:1]) for v in weights)
    )
    sol = solvers.solve(stacked.ref, stacked, w, config, turn=turn)
    x, steps = sol.x, sol.iterations
    v = len(variants)
    return x.reshape((v,) + plans.shape), steps.reshape((v,) + plans.shape[:1])


def boundary_ablation(
    inputs: StudyInputs,
    config: StudyConfig = StudyConfig(),
    weights: Weights = PAPER_WEIGHTS,
    *,
    plans: ArrayLike | None = None,
) -> StudyResult:
    """The four (start, end) variants in one compiled call; metrics use the real history.

    Args:
        inputs: windows (``study_inputs``).
        config: settings; of ``config.eco`` only the solver, turn penalty and dt are used (the
            boundary is what varies, and there is no guard).
        weights: ECO's weights (default the paper's).
        plans: None (default: ``emulate`` samples of ``config.profile``) or (W, S, N, 3)
            plans to study instead, e.g. a learned policy's (``policies.plans_for``).

    Returns:
        StudyResult, one row per variant (deficit, COM, dADE, dFDE, median iterations, offline
        rank by deficit); notes say whether the offline ordering is the paper's closed-loop one.
    """
    variants = [(s, e) for s in STARTS for e in ENDS]
    with precision(config.eco.dtype):
        plans = _plans(inputs, config, plans)
        w, s = plans.shape[:2]
        h, m = _broadcast(inputs, (w, s), plans.dtype)
        flat = plans.reshape((w * s,) + plans.shape[2:])
        wts = Weights(*(jnp.asarray(v, plans.dtype) for v in weights))
        x, steps = _solve_variants(
            flat, h.reshape(w * s, -1, 3), m.reshape(w * s, -1), wts,
            jnp.asarray(config.eco.dt, plans.dtype), config.eco.solver, config.eco.turn,
        )  # fmt: skip
        x = x.reshape((len(variants), w, s) + plans.shape[2:])
        x0 = jnp.broadcast_to(plans, x.shape)
        hv, mv = _broadcast(inputs, x.shape[:3], plans.dtype)
        arrays = _np(_scores(x0, x, hv, mv, inputs.future, config))
    arrays["iterations"] = np.asarray(steps).reshape(len(variants), w, s)
    deficits = [_mean(arrays["deficit_after"][i]) for i in range(len(variants))]
    rank = np.argsort(np.argsort(deficits)) + 1
    rows = [
        (f"{st}+{en}",)
        + tuple(_mean(arrays[k][i]) for k in ("deficit_after", "com_after", "dade", "dfde"))
        + (float(np.median(arrays["iterations"][i])), int(rank[i]))
        for i, (st, en) in enumerate(variants)
    ]
    offline = tuple(variants[i] for i in np.argsort(deficits))
    same = offline == PAPER_ORDER
    note = (
        "offline deficit ordering "
        + " > ".join(f"{a}+{b}" for a, b in offline)
        + (" matches" if same else " differs from")
        + " the paper's closed-loop ordering "
        + " > ".join(f"{a}+{b}" for a, b in PAPER_ORDER)
    )
    arrays["matches_paper_order"] = np.asarray(same)
    columns = ("variant", "deficit", "com", "dade_m", "dfde_m", "iters", "rank")
    return StudyResult(
        "boundary", columns, rows, arrays, dataclasses.asdict(config), weight_grid(weights), (note,)
    )


BASELINES = ("spline", "savgol", "moving_average", "bicycle", "ensemble")  # _apply_operators
OPERATOR_NAMES = (  # the ladder's rows; the "eco:<preset>" rows follow config.PRESETS
    ("raw",) + BASELINES + peers.QP_NAMES + ("eco",) + tuple(peers.preset_rows())
)


@functools.partial(jax.jit, static_argnames=("dt",))
def _apply_operators(plans, history, mask, origin, t_now, *, dt):
    """The baseline operators on (W, S, N, 3) plans, stacked (5, W, S, N, 3)."""

    def over_plans(fn):
        per_window = jax.vmap(fn, in_axes=(0, None, None))
        return jax.vmap(per_window)(plans, history, mask)

    spline = over_plans(operators.smoothing_spline)
    sg = over_plans(operators.savgol)
    ma = over_plans(operators.moving_average)
    bike = over_plans(lambda p, hh, mm: operators.bicycle_fit(p, hh, mm, dt=dt))

    def ensemble(p_ws):  # (W, N, 3) of one sample index
        stacks, valid = operators.overlapping_plans(
            p_ws, origin, t_now, depth=ENSEMBLE_DEPTH, dt=dt
        )
        return jax.vmap(operators.temporal_ensemble)(stacks, valid)

    ens = jnp.swapaxes(jax.vmap(ensemble, in_axes=1)(plans), 0, 1)
    return jnp.stack([spline, sg, ma, bike, ens])


def _window_speed(inputs: StudyInputs, dt: float, dtype) -> jax.Array:
    """(W,) m/s: the logged speed at each window's current pose, from the last history pose
    (|h_-1| / dt), or from the first recorded waypoint when that pose is missing."""
    hist = jnp.asarray(inputs.history, dtype)
    back = jnp.linalg.norm(hist[:, -1, :2], axis=-1) if hist.shape[1] else None
    ahead = jnp.linalg.norm(jnp.asarray(inputs.future, dtype)[:, 0, :2], axis=-1)
    if back is None:
        return ahead / dt
    return jnp.where(jnp.asarray(inputs.history_mask)[:, -1], back, ahead) / dt


@functools.partial(jax.jit, static_argnames="dt")
def _tracker_cost(plans: jax.Array, speed: jax.Array, dt: float) -> jax.Array:
    """HUGSIM's iLQR objective of tracking each plan (O, W, S, N, 3) from (speed, steering 0)."""
    o = plans.shape[0]

    def one(p, v):
        return burden.controller_burden(p, v, jnp.zeros_like(v), dt=dt).cost

    flat = plans.reshape((-1,) + plans.shape[-2:])
    v = jnp.broadcast_to(speed, (o,) + speed.shape).reshape(-1)
    return jax.lax.map(lambda a: one(*a), (flat, v), batch_size=64).reshape(plans.shape[:3])


def _ladder_methods(inputs: StudyInputs, config: StudyConfig, weights: Weights, plans) -> dict:
    """Every row's method on the (W, S, N, 3) plans: {name: ``peers.Timed``}, in row order.

    The five baselines share one compiled call (``_apply_operators``): each of their rows shows
    that call's warm time per plan divided by five; "raw" runs nothing (NaN).
    """
    dtype, dt = plans.dtype, config.eco.dt
    h, m = _broadcast(inputs, plans.shape[:2], dtype)
    count = plans.shape[0] * plans.shape[1]
    args = (
        plans,
        jnp.asarray(inputs.history, dtype),
        jnp.asarray(inputs.history_mask),
        jnp.asarray(inputs.origin, dtype),
        jnp.asarray(inputs.t_now, dtype),
    )
    base, ms = warm_ms_per_plan(_apply_operators, *args, plans=len(BASELINES) * count, dt=dt)
    ok = jnp.zeros(plans.shape[:2], jnp.int32)
    methods = {"raw": peers.Timed(plans, ok, float("nan"))}
    methods |= {name: peers.Timed(base[i], ok, ms) for i, name in enumerate(BASELINES)}
    sides = peers.side_by_side(config.eco.replace(weights=weights), dt=dt)
    for name in sorted(sides, key=lambda n: n not in peers.QP_NAMES):  # the QP rows first
        methods[name] = peers.apply(sides[name], plans, h, m, dt=dt)
    return methods


def _ladder_notes(methods: dict, dt: float) -> tuple:
    """The QP rows left out (if so), and which preset the configured "eco" row is (if one)."""
    same = [
        name
        for name in peers.preset_rows()
        if np.array_equal(np.asarray(methods["eco"].poses), np.asarray(methods[name].poses))
    ]
    alias = (f"eco (the configured ECO) refines every plan as {same[0]} does",) if same else ()
    return peers.qp_note(dt) + alias


def operator_ladder(
    inputs: StudyInputs,
    config: StudyConfig = StudyConfig(),
    weights: Weights = PAPER_WEIGHTS,
    *,
    plans: ArrayLike | None = None,
) -> StudyResult:
    """Every baseline operator, Autoware's QP smoother and ECO on the same plans.

    Rows (``OPERATOR_NAMES``): the raw plans, the five baselines (``operators``, ECO's boundary
    conditions, one compiled call), Autoware's QP smoother end free and end pinned
    (``qp_smoother.smooth``; no history; left out where dt is not a multiple of 0.1 s, with a
    note), "eco" (``config.eco`` with `weights`: what the CLI's ECO options say) and one
    "eco:<name>" row per ``config.PRESETS`` entry (``peers.at_study``). Temporal ensembling
    needs consecutive windows: use ``stride == dt``.

    Args:
        inputs: windows (``study_inputs``).
        config: settings.
        weights: the "eco" row's weights (default the paper's); the presets carry their own.
        plans: None (default: ``emulate`` samples of ``config.profile``) or (W, S, N, 3)
            plans to study instead, e.g. a learned policy's (``policies.plans_for``).

    Returns:
        StudyResult, one row per operator: deficit, COM, ADE to the recorded future (m), dADE,
        dFDE, the tracker cost (HUGSIM's iLQR objective of following the plan from the logged
        speed, steering 0) and ms_per_plan: the warm time per plan of the row's own call
        (``peers``; the baselines' shared call divided by five, NaN for "raw"); arrays (O, W, S)
        in row order, "operators" (O,) and "ms_per_plan" (O,).
    """
    with precision(config.eco.dtype):
        plans = _plans(inputs, config, plans)
        methods = _ladder_methods(inputs, config, weights, plans)
        names = tuple(methods)
        out = jnp.stack([methods[name].poses for name in names])
        arrays = _ladder_scores(inputs, config, plans, out)
    arrays["operators"] = np.asarray(names)
    arrays["ms_per_plan"] = np.asarray([methods[name].ms_per_plan for name in names])
    keys = ("deficit_after", "com_after", "ade", "dade", "dfde", "tracker_cost")
    rows = [
        (name,) + tuple(_mean(arrays[k][i]) for k in keys) + (float(arrays["ms_per_plan"][i]),)
        for i, name in enumerate(names)
    ]
    columns = ("operator", "deficit", "com", "ade_m", "dade_m", "dfde_m", "tracker_cost")
    return StudyResult(
        "operators", columns + ("ms_per_plan",), rows, arrays, dataclasses.asdict(config),
        weight_grid(weights), _ladder_notes(methods, config.eco.dt),
    )  # fmt: skip


def _ladder_scores(inputs: StudyInputs, config: StudyConfig, plans, out) -> dict:
    """Per-plan scores (O, W, S) of the ladder's (O, W, S, N, 3) outputs of (W, S, N, 3) plans."""
    dtype = plans.dtype
    w, s = plans.shape[:2]
    x0 = jnp.broadcast_to(plans, out.shape)
    hv, mv = _broadcast(inputs, out.shape[:3], dtype)
    arrays = _np(_scores(x0, out, hv, mv, inputs.future, config))
    g = jnp.broadcast_to(jnp.asarray(inputs.future, dtype)[:, None], out.shape)
    arrays["ade"] = np.asarray(metrics.ade(out, g))
    speed = jnp.broadcast_to(_window_speed(inputs, config.eco.dt, dtype)[:, None], (w, s))
    arrays["tracker_cost"] = np.asarray(_tracker_cost(out, speed, config.eco.dt))
    return arrays


def deficit_law(
    inputs: StudyInputs,
    config: StudyConfig = StudyConfig(),
    profiles: tuple = LAW_PROFILES,
    weights: Weights = PAPER_WEIGHTS,
    *,
    plans: dict | None = None,
) -> StudyResult:
    """Base deficit vs ECO's improvement across emulated profiles; Spearman rho and p.

    All profiles are emulated in one vmapped call (profiles are pytrees) and refined in one
    ``refine`` call over (P, W, S).

    Args:
        inputs: windows (``study_inputs``).
        config: settings.
        profiles: ``emulate.PROFILES`` names, one row each (default ``LAW_PROFILES``).
        weights: ECO's weights (default the paper's).
        plans: None (default: the emulated `profiles`) or {arm name: (W, S, N, 3) plans}, e.g.
            learned policies' arms (``policies.plans_for``); `profiles` is then ignored and the
            rows are the arms, in the dict's order.

    Returns:
        StudyResult, one row per profile (base deficit, after, improvement = base - after,
        COM before / after); arrays (P, W, S); notes give Spearman rho and p
        (``studies.correlation.spearman``).
    """
    arms = None if plans is None else dict(plans)
    if arms is not None:
        profiles = tuple(arms)
    with precision(config.eco.dtype):
        if arms is None:
            stacked = jax.tree.map(
                lambda *v: jnp.asarray(v, config.eco.dtype),
                *(emulate.PROFILES[p] for p in profiles),
            )
            plans = jax.vmap(lambda prof: _emulate(inputs, config, prof))(stacked)
        else:
            plans = jnp.stack([_plans(inputs, config, arms[a]) for a in profiles])
        h, m = _broadcast(inputs, plans.shape[:3], plans.dtype)
        res = refine(plans, h, m, config=config.eco, weights=weights)
        arrays = _np(_scores(plans, res.poses, h, m, inputs.future, config))
    base = arrays["deficit_before"].mean(axis=(1, 2))
    after = arrays["deficit_after"].mean(axis=(1, 2))
    gain = base - after
    rho, p = spearman(base, gain)
    arrays.update(base=base, after=after, improvement=gain, rho=np.asarray(rho), p=np.asarray(p))
    rows = [
        (name, float(base[i]), float(after[i]), float(gain[i]))
        + (_mean(arrays["com_before"][i]), _mean(arrays["com_after"][i]))
        for i, name in enumerate(profiles)
    ]
    columns = ("profile", "base_deficit", "eco_deficit", "improvement", "com_base", "com_eco")
    kind = "emulated profiles" if arms is None else "given arms"
    note = f"Spearman rho = {rho:.3f}, p = {p:.3g} over {len(profiles)} {kind}"
    return StudyResult(
        "law", columns, rows, arrays, dataclasses.asdict(config), weight_grid(weights), (note,)
    )


def format_table(result: StudyResult, digits: int = 3) -> str:
    """Render a StudyResult's table as aligned text (floats to `digits` decimals)."""

    def cell(v):
        if isinstance(v, float):
            return f"{v:.{digits}f}"
        return str(v)

    body = [[cell(v) for v in row] for row in result.rows]
    head = list(result.columns)
    widths = [max(len(r[i]) for r in [head] + body) for i in range(len(head))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in [head] + body]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines + list(result.notes))
