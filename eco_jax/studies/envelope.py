"""The validity envelope: where ECO repairs plans, and where it distorts plans that are good.

Notation (K history poses, N plan waypoints, period dt; poses at t_i = i dt, i = -K .. N)

    arc cell    (v, a_lat, a_lon, N): yaw rate w = a_lat / v (constant), speed u(t) = v + a_lon t,
                heading theta(t) = w t, position p(t) = int_0^t u(s) (cos w s, sin w s) ds;
                history h_-K .. h_-1 = poses at t < 0, h_0 = p(0) = origin, plan x_j = pose at
                t = (j + 1) dt, headings the arc's tangent. At the current pose the cell's speed,
                lateral acceleration u w and yaw rate are exactly (v, a_lat, a_lat / v).
    feasible    w <= ``MAX_YAW_RATE`` (the "paper" limits' yaw-rate bound) and u(t) >= ``MIN_SPEED``
                over the whole sequence; a feasible arc breaks no "paper" limit (input deficit 0)
    noisy arc   ``emulate`` samples (several profiles) around a feasible arc's plan
    recorded    the recorded future of every window of every log, refined as if it were a plan,
                with the window's own history; speed = mean speed of the future, band by
                ``SPEED_BANDS``; turning when max_j |theta_j| >= 0.2 rad in the ego frame
                (``closed_loop.is_turning``, also the closed loop's rule for turning segments)
    per plan    deficit before / after (``metrics.deficit``, limits "paper"), worse: after > before,
                move = max_j |x*_j - x0_j| (m), dv = max_j |v*_j - v0_j| (m/s) with v_j the speed of
                the chord into x_j from (h_0, x_0 .. x_{N-1}), COM before / after
                (``metrics.hugsim_comfort``, limits "hugsim"), ADE(x*, g) and dADE = ADE(x*, g) -
                ADE(x0, g) (m) against the truth g = the perfect arc (perfect and noisy arcs) or
                the recorded future itself (recorded futures)
    per group   mean deficits, fraction worse, max and p95 move, max dv, mean dADE and ADE, mean
                COM, rows reverted by the guard (``refine`` status ``HARMFUL``), and the variant's
                warm time per plan over every plan of the study (``peers``; the same in each of
                its rows)

Variants (``ENVELOPE_VARIANTS``), name -> one of: ``refine`` keywords applied to the study's ECO
options (``ECO_VARIANTS``: the turn penalties and the guard), a ``RefineConfig`` preset
("eco:<name>", ``peers.at_study``), or an ``AutowareQPConfig`` (Autoware's QP smoother, which
ignores the history and the guard: its status is ``CONVERGED``, nothing is reverted). Each runs
as its own compiled call on every plan of every set (arcs, noisy arcs, recorded futures) per N;
the scores are one more compiled call per N, shared by the variants. The question, the grid and
the results are on the docs page "Where the published objective distorts plans"
(``docs/envelope.md``). The noisy plans are an emulation of policies' sampling noise
(``emulate``), not policy outputs.
"""

import dataclasses
import functools
import math
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from .. import emulate, metrics, qp_smoother
from .._types import ArrayLike
from ..closed_loop import is_turning
from ..config import RefineConfig
from ..data.logs import windows_from_log
from ..qp_smoother import AutowareQPConfig
from ..refine import HARMFUL, precision
from . import peers
from .paper import PAPER_WEIGHTS, StudyResult, weight_grid

if TYPE_CHECKING:  # for annotations only: no import at run time
    from collections.abc import Sequence

    from ..data.io import Log

MAX_YAW_RATE = metrics.LIMITS["paper"].max_yaw_rate  # rad/s: 0.95, the "paper" bound on |w|
MIN_SPEED = 0.5  # m/s: an arc cell must keep at least this speed over its whole sequence
SPEED_BANDS = (0.0, 2.0, 8.0, 15.0, math.inf)  # m/s: band edges of the recorded windows
URBAN_MAX = 12.0  # m/s: "urban" arcs and noisy arcs are at v <= 12 m/s
HIGHWAY_MIN = 15.0  # m/s: "highway" arcs and noisy arcs are at v >= 15 m/s
COLUMNS = (  # the table's columns (``envelope``)
    "set", "group", "variant", "plans", "deficit_before", "deficit_after", "worse", "max_move_m",
    "p95_move_m", "max_dv_mps", "dade_m", "ade_m", "com_before", "com_after", "reverted",
    "ms_per_plan",
)  # fmt: skip
SCORES = ("deficit_before", "deficit_after", "worse", "moved", "dspeed", "dade", "ade",
          "com_before", "com_after")  # fmt: skip

# name -> refine keywords applied to the study's ECO options (the turn-penalty variants of
# docs/objective.md and the do-no-harm guard); each variant is one compiled call
ECO_VARIANTS = {
    "paper": {"turn": "paper"},
    "scaled": {"turn": "scaled"},
    "none": {"turn": "none"},
    "paper+guard": {"turn": "paper", "guard": "deficit"},
}
# the study's default rows: ECO's variants, every config.PRESETS entry that is not one of them
# by name (the presets "paper" and "scaled" are the default options with that turn penalty),
# then Autoware's QP smoother end free and end pinned (studies.peers)
ENVELOPE_VARIANTS = {
    **ECO_VARIANTS,
    **{k: v for k, v in peers.preset_rows().items() if k.removeprefix("eco:") not in ECO_VARIANTS},
    **qp_smoother.PEERS,
}


@dataclasses.dataclass(frozen=True)
class EnvelopeConfig:
    """Static settings of the envelope study (changing one may recompile).

    Attributes:
        speeds: grid speeds v at the current pose, m/s.
        lat_accels: grid lateral accelerations a_lat at the current pose, m/s^2.
        lon_accels: grid longitudinal accelerations a_lon, m/s^2 (constant along the arc).
        ns: plan lengths N of the arcs and noisy arcs.
        recorded_ns: plan lengths N of the recorded futures (a subset of `ns`).
        k: history poses K.
        profiles: ``emulate.PROFILES`` names of the noisy arcs.
        samples: emulated plans per arc and profile.
        seed: the emulator's ``jax.random.key(seed)``.
        max_windows: keep the first windows of each log only (None: all).
        com_limits: HUGSIM COM limits preset.
        eco: the ECO options every variant starts from (``RefineConfig``; a variant replaces
            some of its fields): its ``dt`` is the waypoint period (also the stride between
            recorded windows), its ``limits`` those of the deficit, its ``dtype`` the study's.
    """

    speeds: tuple = (2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0, 25.0, 30.0, 35.0)
    lat_accels: tuple = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5)
    lon_accels: tuple = (-2.0, 0.0, 1.5)
    ns: tuple = (6, 8)
    recorded_ns: tuple = (6,)
    k: int = 2
    profiles: tuple = ("regression_like", "uniad_like", "vavam_like")
    samples: int = 4
    seed: int = 0
    max_windows: int | None = None
    com_limits: str = "hugsim"
    eco: RefineConfig = RefineConfig()

    @classmethod
    def quick(cls, **changes) -> "EnvelopeConfig":
        """The smoke-test size (``eco-jax study envelope --quick``, the notebook): 3 speeds x 3
        lateral accelerations x 3 longitudinal ones, N = 6, one profile, 6 windows per log."""
        small = dict(speeds=(4.0, 12.0, 25.0), lat_accels=(0.0, 1.5, 3.0), ns=(6,),
                     profiles=("vavam_like",), samples=2, max_windows=6)  # fmt: skip
        return cls(**{**small, **changes})


def arc_poses(
    speed: ArrayLike, lat_accel: ArrayLike, lon_accel: ArrayLike, n: int, k: int, dt: float
) -> tuple:
    """Poses of arc cells at t = -K dt .. N dt (see the Notation); numpy float64.

    Args:
        speed: (C,) cell speeds v at the current pose, m/s, > 0.
        lat_accel: (C,) cell lateral accelerations a_lat, m/s^2.
        lon_accel: (C,) cell longitudinal accelerations a_lon, m/s^2.
        n: plan waypoints N.
        k: history poses K.
        dt: period, s.

    Returns:
        (plan (C, N, 3), history (C, K, 3)) in the ego frame of the pose at t = 0.
    """
    v = np.asarray(speed, float)[:, None]
    a = np.asarray(lon_accel, float)[:, None]
    w = np.asarray(lat_accel, float)[:, None] / v
    t = dt * np.arange(-k, n + 1, dtype=float)[None, :]
    turning = np.abs(w) > 1e-12
    ws = np.where(turning, w, 1.0)
    # int_0^t (v + a s) e^{i w s} ds = F(t) - F(0), F(s) = e^{i w s} ((v + a s) / (i w) + a / w^2)
    big_f = lambda s: np.exp(1j * ws * s) * ((v + a * s) / (1j * ws) + a / ws**2)  # noqa: E731
    curve = big_f(t) - big_f(0.0 * t)
    line = v * t + 0.5 * a * t**2
    x = np.where(turning, curve.real, line)
    y = np.where(turning, curve.imag, 0.0)
    poses = np.stack([x, y, w * t], axis=-1)
    return poses[:, k + 1 :], poses[:, :k]


def arc_cells(config: EnvelopeConfig, n: int) -> dict:
    """Every grid cell of plan length `n` and whether it is feasible (numpy, (C,) each).

    Returns:
        dict of (C,) arrays over the grid (lon_accels x speeds x lat_accels, C-order): speed,
        lat_accel, lon_accel, index (i_lon, i_speed, i_lat) and ``feasible``.
    """
    il, iv, ia = np.meshgrid(
        np.arange(len(config.lon_accels)),
        np.arange(len(config.speeds)),
        np.arange(len(config.lat_accels)),
        indexing="ij",
    )
    il, iv, ia = il.ravel(), iv.ravel(), ia.ravel()
    v = np.asarray(config.speeds, float)[iv]
    al = np.asarray(config.lat_accels, float)[ia]
    ag = np.asarray(config.lon_accels, float)[il]
    t_ends = np.array([-config.k * config.eco.dt, n * config.eco.dt])
    u_min = np.min(v[:, None] + ag[:, None] * t_ends[None, :], axis=-1)
    feasible = (al / v <= MAX_YAW_RATE) & (u_min >= MIN_SPEED)
    return {"speed": v, "lat_accel": al, "lon_accel": ag, "i_lon": il, "i_speed": iv,
            "i_lat": ia, "feasible": feasible}  # fmt: skip


def _family(name: str) -> str:
    """Log family of a log name: "nuscenes" for every nuScenes scene, else the name itself."""
    return name.split("_scene")[0]


def band_labels() -> tuple:
    """The labels of the ``SPEED_BANDS``, slowest first ("0-2 m/s", ..., ">=15 m/s")."""
    e = SPEED_BANDS
    return tuple(
        f">={e[i]:g} m/s" if math.isinf(e[i + 1]) else f"{e[i]:g}-{e[i + 1]:g} m/s"
        for i in range(len(e) - 1)
    )


def speed_band(speed) -> np.ndarray:
    """The ``band_labels`` entry of each speed (m/s), as a numpy str array of speed's shape."""
    idx = np.searchsorted(np.asarray(SPEED_BANDS), np.asarray(speed, float), side="right") - 1
    labels = np.asarray(band_labels())
    return labels[np.clip(idx, 0, len(labels) - 1)]


def mean_speed(future, dt: float) -> np.ndarray:
    """Mean speed (m/s) of futures (..., N, 2|3) from the origin: path length / (N dt)."""
    f = np.asarray(future, float)[..., :2]
    p = np.concatenate([np.zeros_like(f[..., :1, :]), f], axis=-2)
    return np.linalg.norm(np.diff(p, axis=-2), axis=-1).sum(-1) / (f.shape[-2] * dt)


def _part(plans, history, mask, truth, **labels) -> dict:
    """One set's plans (B, N, 3), history (B, K, 3), mask (B, K), the reference plans the dADE
    is measured against (B, N, 3) and (B,) labels (numpy)."""
    b = len(plans)
    out = {"plans": plans, "history": history, "mask": mask, "truth": truth}
    defaults = {"cell": -1, "profile": "", "log": "", "lat_accel": np.nan, "lon_accel": np.nan}
    for key, value in {**defaults, **labels}.items():
        out[key] = np.broadcast_to(np.asarray(value), (b,))
    return out


def _arcs(config: EnvelopeConfig, n: int) -> list:
    """The feasible perfect arcs of length `n` and their noisy versions, as two parts."""
    cells = arc_cells(config, n)
    ok = np.flatnonzero(cells["feasible"])  # index into the flat (lon, speed, lat) grid
    cell = {key: cells[key][ok] for key in ("speed", "lat_accel", "lon_accel")}
    plan, hist = arc_poses(cell["speed"], cell["lat_accel"], cell["lon_accel"], n, config.k,
                           config.eco.dt)  # fmt: skip
    mask = np.ones(hist.shape[:2], bool)
    stacked = jax.tree.map(
        lambda *v: jnp.asarray(v, config.eco.dtype), *(emulate.PROFILES[p] for p in config.profiles)
    )
    key = jax.random.key(config.seed)
    noisy = jax.vmap(  # (P, C, S, N, 3): every profile from the same key
        lambda prof: emulate.emulate_batch(
            key, jnp.asarray(plan, config.eco.dtype), config.samples, prof, dt=config.eco.dt
        )
    )(stacked)
    p, c, s = len(config.profiles), len(ok), config.samples

    def rep(a):
        """Broadcast a per-cell array over profiles and samples, flattened like ``stacked``."""
        a = np.asarray(a)
        return np.broadcast_to(a[None, :, None], (p, c, s) + a.shape[1:]).reshape(
            (-1,) + a.shape[1:]
        )

    turning = cell["lat_accel"] > 0
    perfect = _part(plan, hist, mask, plan, set="arc", n=n, cell=ok, turning=turning, **cell)
    noisy = _part(
        np.asarray(noisy).reshape(-1, n, 3), rep(hist), rep(mask), rep(plan), set="noisy", n=n,
        cell=rep(ok), turning=rep(turning), profile=np.repeat(np.asarray(config.profiles), c * s),
        **{key: rep(v) for key, v in cell.items()},
    )  # fmt: skip
    return [perfect, noisy]


def _recorded(logs, n: int, config: EnvelopeConfig) -> dict:
    """The windows of every log (stride dt, the first ``max_windows`` of each) as one part."""
    parts = []
    with precision("float64"):
        for log in logs:
            w = windows_from_log(
                log.times, log.ego_pose, K=config.k, N=n, dt=config.eco.dt, stride=config.eco.dt
            )
            keep = slice(config.max_windows)
            parts.append(
                (np.asarray(w.history)[keep], np.asarray(w.history_mask)[keep],
                 np.asarray(w.future)[keep])
            )  # fmt: skip
    hist, mask, future = (np.concatenate(a) for a in zip(*parts, strict=True))
    names = np.concatenate([np.full(len(p[2]), g.name) for p, g in zip(parts, logs, strict=True)])
    return _part(
        future, hist, mask, future, set="recorded", n=n, log=names,
        speed=mean_speed(future, config.eco.dt), turning=np.asarray(is_turning(future)),
    )  # fmt: skip


def _speeds(p, dt):
    q = jnp.concatenate([jnp.zeros_like(p[..., :1, :2]), p[..., :2]], axis=-2)
    return jnp.linalg.norm(jnp.diff(q, axis=-2), axis=-1) / dt


@functools.partial(jax.jit, static_argnames=("dt", "com_limits"))
def _scores(plans, hist, mask, truth, x, limits, *, dt: float, com_limits: str) -> dict:
    """Per-plan scores of one method's plans `x` (B, N, 3) (one compile per N, every variant)."""
    return {
        "deficit_before": metrics.deficit(plans, hist, mask, dt, limits),
        "deficit_after": metrics.deficit(x, hist, mask, dt, limits),
        "com_before": metrics.hugsim_comfort(plans, com_limits, dt),
        "com_after": metrics.hugsim_comfort(x, com_limits, dt),
        "moved": jnp.max(jnp.linalg.norm(x[..., :2] - plans[..., :2], axis=-1), axis=-1),
        "dspeed": jnp.max(jnp.abs(_speeds(x, dt) - _speeds(plans, dt)), axis=-1),
        "dade": metrics.delta_ade(x, plans, truth),
        "ade": metrics.ade(x, truth),
    }


def _method(spec, base: RefineConfig) -> RefineConfig | AutowareQPConfig:
    """A variant's method: ``refine`` keywords applied to `base`, a preset at `base`'s dt, dtype
    and limits (``peers.at_study``), or Autoware's QP smoother as it is."""
    if isinstance(spec, AutowareQPConfig):
        return spec
    if isinstance(spec, RefineConfig):
        return peers.at_study(spec, base)
    return base.replace(**spec)


def _run_variant(batches: dict, method, config: EnvelopeConfig) -> tuple:
    """One variant over every batch ({N: (plans, history, mask, truth)}): per-plan scores and
    "status" (numpy, concatenated over N), and the variant's warm ms per plan over all of them."""
    limits = config.eco.limits if isinstance(method, AutowareQPConfig) else method.limits
    parts, total_ms, total = [], 0.0, 0
    for plans, hist, mask, truth in batches.values():
        run = peers.apply(method, plans, hist, mask, dt=config.eco.dt)
        scores = _scores(plans, hist, mask, truth, run.poses, limits, dt=config.eco.dt,
                         com_limits=config.com_limits)  # fmt: skip
        parts.append({**scores, "status": run.status})
        total_ms += run.ms_per_plan * len(plans)
        total += len(plans)
    per = {key: np.concatenate([np.asarray(p[key]) for p in parts]) for key in parts[0]}
    return per, total_ms / total


def _inputs(logs, config: EnvelopeConfig):
    """Per N: the batch (plans, history, mask, truth) of every set; the per-plan labels."""
    batches, labels = {}, []
    for n in config.ns:
        parts = _arcs(config, n)
        if n in config.recorded_ns:
            parts.append(_recorded(logs, n, config))
        cat = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
        batches[n] = tuple(
            jnp.asarray(cat.pop(key), bool if key == "mask" else config.eco.dtype)
            for key in ("plans", "history", "mask", "truth")
        )
        labels.append(cat)
    lab = {key: np.concatenate([lb[key] for lb in labels]) for key in labels[0]}
    lab["family"] = np.asarray([_family(g) if g else "" for g in lab["log"]])
    lab["band"] = speed_band(lab["speed"])
    return batches, lab


def envelope(
    logs: "Sequence[Log]",
    config: EnvelopeConfig = EnvelopeConfig(),
    variants: dict = ENVELOPE_VARIANTS,
):
    """The validity envelope: every variant over perfect arcs, noisy arcs and recorded futures.

    Args:
        logs: loaded logs (``data.io.load_logs(dir, "*.npz")``) whose recorded futures are refined.
        config: the grid and settings.
        variants: name -> ``refine`` keywords, a ``RefineConfig`` or an ``AutowareQPConfig``
            (default ``ENVELOPE_VARIANTS``; see the module docstring), one compiled call each. QP
            variants are left out, with a note, where ``config.eco.dt`` is not a whole multiple
            of their time step.

    Returns:
        StudyResult "envelope". ``rows``: one per (set, group, variant) with plans, deficit
        before / after, fraction worse, max / p95 move (m), max speed change (m/s), mean dADE
        and ADE (m), COM before / after, rows reverted and ms per plan (``COLUMNS``).
        ``arrays``: per-plan labels (P,) ("set", "n", "cell", "speed", "lat_accel",
        "lon_accel", "profile", "log", "family", "band", "turning"), per-plan scores (V, P)
        (``SCORES`` and "status"), "variants" (V,), "ms_per_plan" (V,), and grids over the
        perfect arcs
        (V, len(ns), len(lon_accels), len(speeds), len(lat_accels)), NaN where infeasible:
        "grid_<score>" and "grid_noisy_<score>" (means over profiles and samples).
    """
    given = len(variants)
    variants = {
        name: spec
        for name, spec in variants.items()
        if not isinstance(spec, AutowareQPConfig) or peers.qp_fits(spec, config.eco.dt)
    }
    left_out = peers.qp_note(config.eco.dt) if len(variants) < given else ()
    names = tuple(variants)
    with precision(config.eco.dtype):
        batches, lab = _inputs(logs, config)
        per, ms = {}, []
        for name in names:
            per[name], t = _run_variant(batches, _method(variants[name], config.eco), config)
            ms.append(t)
    arrays = dict(lab)
    for key in per[names[0]]:
        arrays[key] = np.stack([per[v][key] for v in names])
    arrays["worse"] = arrays["deficit_after"] > arrays["deficit_before"]
    arrays["variants"] = np.asarray(names)
    arrays["ms_per_plan"] = np.asarray(ms)
    arrays.update(_grids(arrays, config))
    rows = [
        (st, group, name) + _summary(arrays, sel, i)
        for st, group, sel in _groups(arrays, config)
        for i, name in enumerate(names)
    ]
    return StudyResult(
        "envelope", COLUMNS, rows, arrays, dataclasses.asdict(config), weight_grid(PAPER_WEIGHTS),
        left_out + _notes(arrays, config),
    )  # fmt: skip


def _grids(arrays: dict, config: EnvelopeConfig) -> dict:
    """(V, ns, lon, speeds, lat) grids of the perfect arcs' scores and the noisy arcs' means."""
    v = len(arrays["variants"])
    shape = (len(config.lon_accels), len(config.speeds), len(config.lat_accels))
    size = int(np.prod(shape))
    out = {}
    for prefix, st in (("grid_", "arc"), ("grid_noisy_", "noisy")):
        for key in SCORES:
            g = np.full((v, len(config.ns), size), np.nan)
            for j, n in enumerate(config.ns):
                sel = (arrays["set"] == st) & (arrays["n"] == n)
                cell = arrays["cell"][sel]
                vals = arrays[key][:, sel].astype(float)
                sums = np.zeros((v, size))
                counts = np.bincount(cell, minlength=size)
                for i in range(v):
                    sums[i] = np.bincount(cell, weights=vals[i], minlength=size)
                g[:, j] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
            out[prefix + key] = g.reshape((v, len(config.ns)) + shape)
    return out


def _groups(arrays: dict, config: EnvelopeConfig) -> list:
    """(set, group, mask) of the table: arcs and noisy arcs by speed, recorded futures by log
    family, then by (family, speed band, turning / straight); empty groups are dropped."""
    st, speed = arrays["set"], arrays["speed"]
    urban, highway = speed <= URBAN_MAX, speed >= HIGHWAY_MIN
    speed_groups = (("all", True), (f"v<={URBAN_MAX:g}", urban), (f"v>={HIGHWAY_MIN:g}", highway))
    out = [("arc", g, (st == "arc") & m) for g, m in speed_groups]
    for prof in config.profiles:
        noisy = (st == "noisy") & (arrays["profile"] == prof)
        out += [("noisy", f"{prof} {g}", noisy & m) for g, m in speed_groups]
    rec = st == "recorded"
    turn = arrays["turning"]
    out.append(("recorded", "all", rec))
    families = list(dict.fromkeys(arrays["family"][rec]))
    for fam in families:
        f = rec & (arrays["family"] == fam)
        out += [("recorded", fam, f), ("recorded", f"{fam} turning", f & turn)]
        out.append(("recorded", f"{fam} straight", f & ~turn))
    for fam in families:
        for band in band_labels():
            for label, t in (("turning", turn), ("straight", ~turn)):
                sel = rec & (arrays["family"] == fam) & (arrays["band"] == band) & t
                out.append(("recorded", f"{fam} {band} {label}", sel))
    return [(a, b, np.broadcast_to(m, st.shape)) for a, b, m in out if np.any(m)]


def _summary(arrays: dict, sel: np.ndarray, i: int) -> tuple:
    moved = arrays["moved"][i, sel]
    return (
        int(np.sum(sel)),
        float(np.mean(arrays["deficit_before"][i, sel])),
        float(np.mean(arrays["deficit_after"][i, sel])),
        float(np.mean(arrays["worse"][i, sel])),
        float(np.max(moved)),
        float(np.percentile(moved, 95)),
        float(np.max(arrays["dspeed"][i, sel])),
        float(np.mean(arrays["dade"][i, sel])),
        float(np.mean(arrays["ade"][i, sel])),
        float(np.mean(arrays["com_before"][i, sel])),
        float(np.mean(arrays["com_after"][i, sel])),
        int(np.sum(arrays["status"][i, sel] == HARMFUL)),
        float(arrays["ms_per_plan"][i]),
    )


def _notes(arrays: dict, config: EnvelopeConfig) -> tuple:
    """One line per variant: how many perfect arcs got a deficit, and the worst one."""
    notes = []
    arc = arrays["set"] == "arc"
    for i, name in enumerate(arrays["variants"]):
        after = arrays["deficit_after"][i, arc]
        j = int(np.argmax(after + 1e-6 * arrays["moved"][i, arc]))
        at = {k: arrays[k][arc][j] for k in ("speed", "lat_accel", "lon_accel", "n")}
        notes.append(
            f"{name}: {int(np.sum(after > 0))} of {int(arc.sum())} feasible perfect arcs get a "
            f"deficit; worst v={at['speed']:g} m/s a_lat={at['lat_accel']:g} "
            f"a_lon={at['lon_accel']:g} N={at['n']}: deficit 0 -> {after[j]:.3f}, "
            f"move {arrays['moved'][i, arc][j]:.2f} m, dv {arrays['dspeed'][i, arc][j]:.1f} m/s"
        )
    return tuple(notes)
