"""The paper's figures, on real logs: plotting functions and ``make_figures`` (PNG files).

Each ``plot_*`` function draws one kind of panel on a matplotlib ``Axes`` from plain arrays
(the notebooks call them after computing the arrays with ``eco_jax`` in the open);
``make_figures`` computes every figure on the bundled nuScenes sample
(``data.io.load_sample()``, CC BY-NC-SA 4.0) and writes it as a PNG.

Figures (file name: what it shows; the ECO paper's counterpart)
    quickstart_plans.png     raw vs refined plans, history, pinned endpoint, violations (Fig. 6)
    where_errors_arise.png   violation and waypoint-collision rate by horizon index (Fig. 3a / 3b)
    weight_sweep.png         deficit, dADE and COM over (w_c, w_d), paper and tuned weights marked
    boundary_ablation.png    the four (start, end) boundary variants (Table II)
    operator_ladder.png      baseline operators vs ECO, same boundary conditions (Fig. 6)
    closed_loop_scores.png   closed-loop HD-style score with / without ECO per profile
    deficit_law.png          base deficit vs closed-loop improvement, Spearman rho (Fig. 5)
    closed_loop_birdseye.png one rollout pair, without and with ECO (the teaser)

The plans are emulated (``emulate``: an emulation of a generative policy's sampling noise around
the recorded future, not a policy), so the numbers illustrate the method, not a policy.
Needs matplotlib (the ``notebooks`` extra). Figures are built without pyplot (``Figure``), so the
caller's backend is left alone and nothing is shown; a notebook displays a returned figure.
``jax_enable_x64`` is the caller's to set (the CLI and the notebooks set it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from . import closed_loop, emulate, metrics, studies, tune
from .cost import Weights
from .data import io
from .data.logs import windows_from_log
from .refine import refine

DPI = 100  # dots per inch of the written PNGs (small files for docs/)
PAPER_WEIGHTS = studies.PAPER_WEIGHTS

# One colour per role, used by every figure (colour-blind-safe Tableau pairs).
RAW = "#e15759"  # the policy's (emulated) plan
ECO = "#4e79a7"  # the refined plan
MEAN = "#f28e2b"  # the per-index mean of S samples
TRUTH = "#59a14f"  # the recorded future
HISTORY = "#555555"  # executed poses
VIOLATION = "#d62728"
OTHER = "#9c9c9c"


# ----------------------------------------------------------------------------------- panels


def plot_plan(
    ax: Axes,
    raw: np.ndarray,
    refined: np.ndarray,
    history: np.ndarray,
    history_mask: np.ndarray,
    *,
    future: np.ndarray | None = None,
    viol_raw: np.ndarray | None = None,
    viol_refined: np.ndarray | None = None,
    title: str | None = None,
    legend: bool = True,
) -> None:
    """Draw one window: history, current pose, raw and refined plans, pinned endpoint.

    Args:
        ax: the axes.
        raw: (N, 2|3) the policy's plan, ego frame (x forward, y left), metres.
        refined: (N, 2|3) the refined plan.
        history: (K, 3) executed poses, oldest first; history_mask (K,) bool.
        future: (N, 2|3) the recorded future, drawn thin when given.
        viol_raw, viol_refined: (N,) bool, waypoints that break a motion limit (ringed).
        title: the panel title.
        legend: draw the legend.
    """
    raw, refined = np.asarray(raw), np.asarray(refined)
    hist = np.asarray(history)[np.asarray(history_mask, bool)]
    anchors = np.concatenate([hist[:, :2], np.zeros((1, 2))])
    if future is not None:
        fut = np.concatenate([np.zeros((1, 2)), np.asarray(future)[:, :2]])
        ax.plot(fut[:, 0], fut[:, 1], "-", color=TRUTH, lw=1.2, alpha=0.8, label="recorded future")
    ax.plot(anchors[:, 0], anchors[:, 1], "s-", color=HISTORY, ms=5, lw=1.5, label="history")
    ax.plot(0.0, 0.0, marker=(3, 0, -90), color="black", ms=10, ls="none", label="current pose")
    for plan, color, ls, name in ((raw, RAW, "--", "raw plan"), (refined, ECO, "-", "ECO")):
        p = np.concatenate([np.zeros((1, 2)), plan[:-1, :2]])  # from h_0, endpoint drawn apart
        ax.plot(p[:, 0], p[:, 1], ls, color=color, lw=1.8, marker="o", ms=4, label=name)
        ax.plot(plan[-2:, 0], plan[-2:, 1], ls, color=color, lw=1.8)
    ax.plot(
        raw[-1, 0],
        raw[-1, 1],
        "*",
        color="black",
        ms=13,
        mfc="gold",
        ls="none",
        label="pinned endpoint",
    )
    ringed = False
    for plan, viol in ((raw, viol_raw), (refined, viol_refined)):
        if viol is None or not np.any(viol):
            continue
        v = plan[np.asarray(viol, bool)]
        ax.plot(
            v[:, 0],
            v[:, 1],
            "o",
            ms=13,
            mfc="none",
            mec=VIOLATION,
            mew=1.6,
            ls="none",
            label=None if ringed else "violates a limit",
        )
        ringed = True
    ax.set_xlabel("x, forward (m)")
    ax.set_ylabel("y, left (m)")
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(fontsize=7, loc="best", framealpha=0.85)


def plot_rates(
    ax: Axes,
    curves: Mapping[str, np.ndarray],
    *,
    dt: float,
    ylabel: str,
    title: str | None = None,
    colors: Mapping[str, str] | None = None,
) -> None:
    """Rates per horizon index, one line per curve (the paper's Fig. 3 style).

    Args:
        ax: the axes.
        curves: label -> (N,) rate in [0, 1] at waypoint i (time (i + 1) dt ahead).
        dt: waypoint period, seconds.
        ylabel: the quantity, e.g. "violation rate".
        title: the panel title.
        colors: label -> colour (default cycle otherwise).
    """
    for name, rate in curves.items():
        rate = np.asarray(rate, float)
        t = dt * np.arange(1, rate.shape[0] + 1)
        color = None if colors is None else colors.get(name)
        ax.plot(t, 100.0 * rate, "o-", lw=1.8, ms=5, label=name, color=color)
    top = max((100.0 * float(np.max(r)) for r in curves.values()), default=0.0)
    if top == 0.0:
        ax.text(0.5, 0.5, "no event in this batch", transform=ax.transAxes, ha="center",
                color=OTHER)  # fmt: skip
    ax.set_xlabel("waypoint time ahead (s)")
    ax.set_ylabel(f"{ylabel} (%)")
    ax.set_ylim(0.0, 1.15 * top if top > 0 else 1.0)
    if title:
        ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def _log_edges(values: np.ndarray) -> np.ndarray:
    lv = np.log10(values)
    mid = 0.5 * (lv[1:] + lv[:-1])
    return 10.0 ** np.concatenate([[2 * lv[0] - mid[0]], mid, [2 * lv[-1] - mid[-1]]])


def plot_heatmap(
    ax: Axes,
    values: np.ndarray,
    x_values: np.ndarray,
    y_values: np.ndarray,
    *,
    xlabel: str,
    ylabel: str,
    title: str,
    cbar_label: str,
    marks: Mapping[str, tuple[float, float]] | None = None,
    cmap: str = "viridis",
    fmt: str = "{:.2f}",
    vmin: float | None = None,
    vmax: float | None = None,
) -> None:
    """A heatmap over a log-spaced 2-D grid with annotated cells and marked points.

    Args:
        ax: the axes.
        values: (Y, X) cell values.
        x_values: (X,) increasing positive grid values (log axis); y_values (Y,) likewise.
        xlabel, ylabel, title: labels (with units).
        cbar_label: the colour bar's label.
        marks: label -> (x, y) points drawn on top (e.g. the paper's and the tuned weights).
        cmap: matplotlib colour map.
        fmt: format of the cell annotations.
        vmin, vmax: the colour range (default: the values' range, widened if it is empty).
    """
    values = np.asarray(values, float)
    xv, yv = np.asarray(x_values, float), np.asarray(y_values, float)
    lo = np.nanmin(values) if vmin is None else vmin
    hi = np.nanmax(values) if vmax is None else vmax
    if hi - lo < 1e-12:  # a constant map: one unit of range above it
        hi = lo + 1.0
    ye = _log_edges(yv)
    mesh = ax.pcolormesh(_log_edges(xv), ye, values, cmap=cmap, vmin=lo, vmax=hi, shading="flat")
    ax.set_xscale("log")
    ax.set_yscale("log")
    for iy, y in enumerate(yv):
        y_text = y * (ye[iy] / y) ** 0.6  # below the centre, clear of a marker there
        for ix, x in enumerate(xv):
            v = values[iy, ix]
            r, g, b, _ = mesh.cmap(mesh.norm(v))
            light = 0.299 * r + 0.587 * g + 0.114 * b > 0.5  # luminance of the cell
            ax.text(x, y_text, fmt.format(v), ha="center", va="center", fontsize=7,
                    color="black" if light else "white")  # fmt: skip
    styles = ({"marker": "*", "ms": 16, "mfc": "gold"}, {"marker": "P", "ms": 12, "mfc": "#ff9da7"})
    for (name, (x, y)), style in zip((marks or {}).items(), styles * 4, strict=False):
        ax.plot(x, y, ls="none", mec="black", mew=1.2, label=name, **style)
    if marks:
        ax.legend(fontsize=7, loc="upper left", framealpha=0.85)
    ax.set_xticks(xv, [f"{v:.3g}" for v in xv], fontsize=8)
    ax.set_yticks(yv, [f"{v:.3g}" for v in yv], fontsize=8)
    ax.minorticks_off()
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.figure.colorbar(mesh, ax=ax, label=cbar_label)


def plot_bars(
    ax: Axes,
    labels: Sequence[str],
    values: np.ndarray,
    *,
    ylabel: str,
    title: str,
    baseline: float | None = None,
    baseline_label: str = "raw plans",
    colors: Sequence[str] | None = None,
    fmt: str = "{:.3f}",
) -> None:
    """Bars, one per label, annotated with their values; an optional dashed baseline.

    Args:
        ax: the axes.
        labels: (B,) bar labels.
        values: (B,) bar heights.
        ylabel: the quantity with its unit.
        title: the panel title.
        baseline: a reference value (e.g. the raw plans') drawn as a dashed line.
        baseline_label: the legend entry of the baseline.
        colors: (B,) bar colours (default: ECO's blue).
        fmt: format of the annotations.
    """
    values = np.asarray(values, float)
    x = np.arange(len(labels))
    bars = ax.bar(x, values, color=list(colors) if colors is not None else ECO, width=0.65)
    for b, v in zip(bars, values, strict=True):
        ax.annotate(
            fmt.format(v),
            (b.get_x() + b.get_width() / 2, v),
            ha="center",
            va="bottom" if v >= 0 else "top",
            fontsize=7,
            xytext=(0, 2 if v >= 0 else -2),
            textcoords="offset points",
        )
    if baseline is not None:
        ax.axhline(
            baseline, color=RAW, ls="--", lw=1.5, label=f"{baseline_label} ({fmt.format(baseline)})"
        )
        ax.legend(fontsize=7)
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    lo, hi = min(0.0, values.min(), baseline or 0.0), max(0.0, values.max(), baseline or 0.0)
    pad = 0.15 * (hi - lo or 1.0)
    ax.set_ylim(lo - (pad if lo < 0 else 0.0), hi + pad)


def plot_paired_bars(
    ax: Axes,
    groups: Sequence[str],
    without: np.ndarray,
    with_eco: np.ndarray,
    *,
    ylabel: str,
    title: str,
    without_err: np.ndarray | None = None,
    with_err: np.ndarray | None = None,
) -> None:
    """Without / with ECO bars per group (e.g. per emulator profile), with optional error bars.

    Args:
        ax: the axes.
        groups: (G,) group labels.
        without, with_eco: (G,) values; without_err, with_err: (G,) error bar half-lengths.
        ylabel, title: labels.
    """
    x = np.arange(len(groups))
    w = 0.38
    for off, v, e, color, name in (
        (-w / 2, without, without_err, RAW, "without ECO"),
        (w / 2, with_eco, with_err, ECO, "with ECO"),
    ):
        bars = ax.bar(x + off, v, w, yerr=e, color=color, capsize=3, label=name)
        for b, val in zip(bars, np.asarray(v, float), strict=True):
            ax.annotate(
                f"{val:.3f}",
                (b.get_x() + b.get_width() / 2, val),
                ha="center",
                va="bottom",
                fontsize=7,
                xytext=(0, 2),
                textcoords="offset points",
            )
    ax.set_xticks(x, groups)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.set_ylim(0.0, 1.3 * max(np.max(without), np.max(with_eco), 1e-9))
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", ncols=2)


def plot_law(
    ax: Axes,
    base_deficit: np.ndarray,
    improvement: np.ndarray,
    labels: Sequence[str],
    *,
    ylabel: str,
    title: str,
) -> tuple[float, float]:
    """The deficit law: base deficit vs improvement after ECO, with Spearman's rho and p.

    Args:
        ax: the axes.
        base_deficit: (P,) fraction of violating waypoints of each profile's raw plans.
        improvement: (P,) the improvement after ECO (same sign convention: higher = better).
        labels: (P,) profile names.
        ylabel, title: labels.

    Returns:
        (rho, p) of ``scipy.stats.spearmanr`` (NaN when P < 3 or a side is constant).
    """
    import scipy.stats

    x, y = 100.0 * np.asarray(base_deficit, float), np.asarray(improvement, float)
    if x.shape[0] >= 3 and np.ptp(x) > 0 and np.ptp(y) > 0:
        res = scipy.stats.spearmanr(x, y)
        rho, p = float(res.statistic), float(res.pvalue)
    else:
        rho, p = float("nan"), float("nan")
    ax.scatter(x, y, s=45, color=ECO, edgecolor="black", zorder=3)
    for xi, yi, name in zip(x, y, labels, strict=True):
        ax.annotate(name, (xi, yi), fontsize=7, xytext=(4, 4), textcoords="offset points")
    if x.shape[0] >= 2 and np.ptp(x) > 0:
        k, c = np.polyfit(x, y, 1)
        xs = np.linspace(x.min(), x.max(), 2)
        ax.plot(xs, k * xs + c, "--", color=OTHER, lw=1.2, label="least-squares line")
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xlabel("base deficit of the raw plans (% of waypoints)")
    ax.set_ylabel(ylabel)
    p_text = f"p = {p:.3f}" if not p < 0.001 else "p < 0.001"
    ax.set_title(f"{title}\nSpearman rho = {rho:.2f}, {p_text} (P = {x.shape[0]})", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    return rho, p


def plot_birdseye(
    ax: Axes,
    scene: closed_loop.Scene,
    rollouts: Mapping[str, tuple[np.ndarray, int]],
    *,
    title: str,
    agent_time: float | None = None,
    margin: float = 12.0,
) -> None:
    """A bird's-eye view of closed-loop rollouts on one scene (world frame).

    Args:
        ax: the axes.
        scene: the padded scene (``closed_loop.scene_from_log``).
        rollouts: label -> ((S + 1, 3) executed world poses, steps played).
        title: the panel title.
        agent_time: s, log time at which the agents' boxes are drawn (default: the log's start).
        margin: metres of view around the rollouts.
    """
    times = np.asarray(scene.times)
    real = times <= float(scene.t_end) + 1e-9
    route = np.asarray(scene.ego)[real]
    ax.plot(route[:, 0], route[:, 1], "-", color=TRUTH, lw=5, alpha=0.35, label="logged route")
    pts = [route[:1, :2]]
    colors = (RAW, ECO, MEAN, OTHER)
    for (name, (poses, steps)), color in zip(rollouts.items(), colors, strict=False):
        p = np.asarray(poses)[: int(steps) + 1]
        pts.append(p[:, :2])
        ax.plot(p[:, 0], p[:, 1], "-", color=color, lw=2.0, label=f"{name} ({int(steps)} steps)")
        ax.plot(p[-1, 0], p[-1, 1], "o", color=color, ms=6)
    pts = np.concatenate(pts)
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    j = int(np.argmin(np.abs(times - (times[0] if agent_time is None else agent_time))))
    pose, valid, size = (
        np.asarray(scene.agent_pose),
        np.asarray(scene.agent_valid),
        np.asarray(scene.agent_size),
    )
    drawn = False
    for a in range(pose.shape[0]):
        track = pose[a][valid[a]]
        if track.shape[0] == 0:
            continue
        inside = np.all((track[:, :2] > lo) & (track[:, :2] < hi), axis=1)
        if not inside.any():
            continue
        ax.plot(track[inside, 0], track[inside, 1], "-", color=OTHER, lw=0.8, alpha=0.6)
        if valid[a, j]:
            box = np.concatenate([pose[a, j], size[a]])
            corners = np.asarray(metrics.box_corners(jnp.asarray(box)))
            ax.add_patch(
                Polygon(
                    corners,
                    closed=True,
                    fc="#bab0ac",
                    ec="black",
                    lw=0.8,
                    label=None if drawn else f"agents at t = {times[j]:.1f} s",
                )
            )
            drawn = True
    far = np.linalg.norm(route[:, :2] - route[0, :2], axis=1) > 1.0  # direction of travel
    ahead = route[int(np.argmax(far))] if far.any() else route[0]
    d = (ahead[:2] - route[0, :2]) / max(float(np.linalg.norm(ahead[:2] - route[0, :2])), 1e-9)
    ax.plot(route[0, 0], route[0, 1], "o", color="black", ms=7, ls="none", label="start")
    ax.annotate("", xy=tuple(route[0, :2] + 6.0 * d), xytext=tuple(route[0, :2]),
                arrowprops={"arrowstyle": "-|>", "color": "black", "lw": 1.8})  # fmt: skip
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("world x (m)")
    ax.set_ylabel("world y (m)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))


# ------------------------------------------------------------------------------ computations

N, K, DT = 6, 2, 0.5  # plan waypoints, history poses, s: the paper's setting
PROFILE = "vavam_like"  # the generative profile (the paper's VaVAM: 44 % deficit)


def _windows(log, stride: float, max_windows: int | None = None):
    w = windows_from_log(log.times, log.ego_pose, K=K, N=N, dt=DT, stride=stride)
    w = type(w)(*(np.asarray(a) for a in w))
    return w if max_windows is None else type(w)(*(a[:max_windows] for a in w))


def _with_samples(a: np.ndarray, s: int) -> np.ndarray:
    """(W, ...) -> (W, S, ...) by broadcasting (a copy, so it can be reshaped)."""
    return np.array(np.broadcast_to(a[:, None], (a.shape[0], s) + a.shape[1:]))


def _subplots(nrows: int, ncols: int, *, figsize: tuple[float, float]):
    """A pyplot-free Figure and its axes (a single Axes when 1 x 1, else an array)."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols)


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    return path


def _fig_quickstart(logs, outdir: Path, quick: bool) -> Path:
    log = logs[0]
    s = 2 if quick else 4
    w = _windows(log, stride=1.0)
    raw = np.asarray(
        emulate.emulate_batch(
            jax.random.key(0), jnp.asarray(w.future), s, emulate.PROFILES[PROFILE], dt=DT
        )
    )
    hist, mask = _with_samples(w.history, s), _with_samples(w.history_mask, s)
    res = refine(raw, hist, mask, dt=DT)
    v_raw = np.asarray(metrics.violations(raw, hist, mask, DT).any)
    v_eco = np.asarray(metrics.violations(res.poses, hist, mask, DT).any)
    # the four windows whose worst sample breaks the most limits (one sample each)
    best = v_raw.sum(-1).argmax(-1)
    count = v_raw.sum(-1).max(-1)
    order = np.argsort(-count, kind="stable")[:4]
    fig, axes = _subplots(2, 2, figsize=(11, 7.5))
    for i, (ax, wi) in enumerate(zip(axes.ravel(), order, strict=False)):
        si = best[wi]
        plot_plan(
            ax,
            raw[wi, si],
            np.asarray(res.poses[wi, si]),
            w.history[wi],
            w.history_mask[wi],
            future=w.future[wi],
            viol_raw=v_raw[wi, si],
            viol_refined=v_eco[wi, si],
            legend=i == 0,
            title=f"{log.name}, t = {w.t_now[wi]:.1f} s: violating waypoints "
            f"{int(v_raw[wi, si].sum())} -> {int(v_eco[wi, si].sum())}",
        )
    fig.suptitle(
        "ECO on real nuScenes windows (emulated generative plans, paper limits; y stretched)"
    )
    fig.tight_layout()
    return _save(fig, outdir / "quickstart_plans.png")


def _fig_where_errors(logs, outdir: Path, quick: bool) -> Path:
    s = 4 if quick else 8
    use = logs[:1] if quick else logs
    parts = [(log, _windows(log, stride=1.0 if quick else 0.5)) for log in use]
    future = np.concatenate([w.future for _, w in parts])
    raw = np.asarray(
        emulate.emulate_batch(
            jax.random.key(0), jnp.asarray(future), s, emulate.PROFILES[PROFILE], dt=DT
        )
    )
    hist = _with_samples(np.concatenate([w.history for _, w in parts]), s)
    mask = _with_samples(np.concatenate([w.history_mask for _, w in parts]), s)
    eco_plans = np.asarray(refine(raw, hist, mask, dt=DT).poses)
    mean = np.asarray(metrics.mean_plan(raw))
    viol = {
        "single sample": metrics.violations(raw, hist, mask, DT).any,
        f"mean of {s} samples": metrics.violations(mean, hist[:, 0], mask[:, 0], DT).any,
        "single sample + ECO": metrics.violations(eco_plans, hist, mask, DT).any,
    }
    coll = {name: [] for name in viol}
    start = 0
    for log, w in parts:
        boxes = metrics.agent_boxes_from_log(log, w.t_now, w.origin, n=N, dt=DT)
        sl = slice(start, start + w.future.shape[0])
        start = sl.stop
        b, v = np.asarray(boxes.boxes)[:, None], np.asarray(boxes.valid)[:, None]
        for name, plans in zip(coll, (raw[sl], mean[sl][:, None], eco_plans[sl]), strict=True):
            coll[name].append(np.asarray(metrics.waypoint_collisions(plans, b, v)).reshape(-1, N))
    colors = dict(zip(viol, (RAW, MEAN, ECO), strict=True))
    fig, (ax_c, ax_v) = _subplots(1, 2, figsize=(11, 4))
    plot_rates(
        ax_c,
        {k: np.concatenate(v).mean(0) for k, v in coll.items()},
        dt=DT,
        ylabel="waypoint-collision rate",
        colors=colors,
        title="(a) ego box at a waypoint overlaps a logged agent",
    )
    plot_rates(
        ax_v,
        {k: np.asarray(metrics.violation_profile(v)) for k, v in viol.items()},
        dt=DT,
        ylabel="violation rate",
        colors=colors,
        title="(b) waypoint breaks a motion limit (paper limits)",
    )
    fig.suptitle(f"Where errors arise: {future.shape[0]} real windows x {s} emulated samples")
    fig.tight_layout()
    return _save(fig, outdir / "where_errors_arise.png")


def sweep_grid(
    wc_factors: Sequence[float], wd_factors: Sequence[float], center: Weights = PAPER_WEIGHTS
) -> Weights:
    """A (G,) weights grid over (w_c, w_d), w_s fixed at the centre's; cells row-major in w_d.

    Holding w_s fixed loses nothing: ECO's argmin is unchanged when all weights are scaled.

    Args:
        wc_factors: (C,) multipliers of the centre's w_c.
        wd_factors: (D,) multipliers of the centre's w_d.
        center: the grid's centre (default the paper's weights).

    Returns:
        Weights with (D * C,) leaves; cell (i_d, i_c) is g = i_d * C + i_c, so a (G,) result
        reshapes to (D, C) (rows w_d, columns w_c).
    """
    wd, wc = np.meshgrid(
        float(center.w_d) * np.asarray(wd_factors, float),
        float(center.w_c) * np.asarray(wc_factors, float),
        indexing="ij",
    )
    return Weights(np.full(wc.size, float(center.w_s)), wc.ravel(), wd.ravel())


WC_FACTORS = (1 / 9, 1 / 3, 1.0, 3.0, 9.0)  # x the paper's w_c
WD_FACTORS = (1 / 9, 1 / 3, 1.0, 3.0, 10.0, 100.0, 1000.0)  # x the paper's w_d (to 50)
SWEEP_PANELS = (  # arrays key, title, colour-bar label, cmap, cell format, (vmin, vmax)
    ("deficit_after", "deficit after ECO", "% of waypoints", "magma_r", "{:.1f}", (0.0, None)),
    ("dade", "dADE (refined - raw)", "cm, negative = closer to the log", "viridis", "{:+.1f}",
     (None, None)),
    ("com_after", "HUGSIM COM after ECO", "% of plans comfortable", "viridis", "{:.0f}",
     (0.0, 100.0)),
)  # fmt: skip


def plot_sweep(
    result: studies.StudyResult,
    wc: np.ndarray,
    wd: np.ndarray,
    marks: Mapping[str, tuple[float, float]],
):
    """The weight sweep's three heatmaps (deficit, dADE, COM after ECO, in %, cm, %).

    Args:
        result: ``studies.weight_sweep`` on a ``sweep_grid`` (arrays (G, W, S), G = D * C).
        wc: (C,) the grid's w_c values; wd: (D,) its w_d values.
        marks: label -> (w_c, w_d) points to mark (at w_s = the grid's).

    Returns:
        The matplotlib Figure.
    """
    fig, axes = _subplots(1, 3, figsize=(16, 4.6))
    for ax, (key, title, unit, cmap, fmt, (vmin, vmax)) in zip(axes, SWEEP_PANELS, strict=True):
        vals = 100.0 * result.arrays[key].mean(axis=(1, 2)).reshape(len(wd), len(wc))
        plot_heatmap(ax, vals, wc, wd, xlabel="w_c (turn penalty)", ylabel="w_d (deviation)",
                     title=f"{title} (w_s = 3)", cbar_label=unit, marks=marks, cmap=cmap,
                     fmt=fmt, vmin=vmin, vmax=vmax)  # fmt: skip
    fig.tight_layout()
    return fig


def _fig_weight_sweep(logs, outdir: Path, quick: bool) -> Path:
    cfg = studies.StudyConfig(samples=2, max_windows=8 if quick else 24)
    inputs = studies.study_inputs(logs[:2], cfg)
    wc_f, wd_f = ((1 / 3, 1.0, 3.0), (1 / 3, 1.0, 100.0)) if quick else (WC_FACTORS, WD_FACTORS)
    grid = sweep_grid(wc_f, wd_f)
    res = studies.weight_sweep(inputs, cfg, grid)
    marks = {"paper (3, 8, 0.05)": (float(PAPER_WEIGHTS.w_c), float(PAPER_WEIGHTS.w_d))}
    tuned = "tuning skipped (quick)"
    if not quick:  # the fit compiles refine's implicit gradient: the slowest part of the figure
        ds = tune.proxy_dataset(logs[:2], seed=0, stride=2.0)
        fit = tune.fit_weights(ds, tune.default_proxy(), steps=8)
        scale = float(PAPER_WEIGHTS.w_s) / float(fit.weights.w_s)  # same argmin, w_s = 3
        marks["gradient-tuned"] = (float(fit.weights.w_c) * scale, float(fit.weights.w_d) * scale)
        tuned = f"tuned: {fit.evaluations} gradient evaluations of the HD proxy"
    c = len(wc_f)
    fig = plot_sweep(res, np.asarray(grid.w_c)[:c], np.asarray(grid.w_d)[::c], marks)
    fig.suptitle(
        f"Weight sweep on {inputs.future.shape[0]} real windows x {cfg.samples} emulated samples; "
        + tuned,
        y=1.02,
    )
    return _save(fig, outdir / "weight_sweep.png")


def _fig_ablations(logs, outdir: Path, quick: bool) -> list[Path]:
    cfg = studies.StudyConfig(samples=2, max_windows=8 if quick else 24)
    inputs = studies.study_inputs(logs[:1] if quick else logs[:2], cfg)
    out = []
    for result, fname, title in (
        (
            studies.boundary_ablation(inputs, cfg),
            "boundary_ablation.png",
            "Boundary ablation (the paper's Table II)",
        ),
        (
            studies.operator_ladder(inputs, cfg),
            "operator_ladder.png",
            "Operator ladder: same boundary conditions as ECO (the paper's Fig. 6)",
        ),
    ):
        out.append(
            _save(study_figure(result, title, inputs.future.shape[0], cfg.samples), outdir / fname)
        )
    return out


def study_figure(result: studies.StudyResult, title: str, windows: int, samples: int):
    """Deficit, COM and dADE bars of a boundary-ablation or operator-ladder ``StudyResult``.

    Args:
        result: ``studies.boundary_ablation`` or ``studies.operator_ladder`` output.
        title: the figure's title.
        windows, samples: W and S, for the title.

    Returns:
        The matplotlib Figure (three panels; the raw plans' values dashed).
    """
    col = {c: i for i, c in enumerate(result.columns)}
    rows = [r for r in result.rows if r[0] not in ("base", "raw")]
    labels = [
        str(r[0]).replace("+", "\n+ ") if "+" in str(r[0]) else str(r[0]).replace("_", "\n")
        for r in rows
    ]
    deficit_key, com_key, dade_key = "deficit", "com", "dade_m"
    colors = [ECO if r[0] in ("eco", "history+pinned") else OTHER for r in rows]  # ECO as defined
    a = result.arrays
    fig, axes = _subplots(1, 3, figsize=(14, 4.2))
    plot_bars(
        axes[0],
        labels,
        [100 * r[col[deficit_key]] for r in rows],
        ylabel="deficit (% of waypoints)",
        title="kinematic deficit (lower is better)",
        baseline=100 * float(np.mean(a["deficit_before"])),
        colors=colors,
        fmt="{:.1f}",
    )
    plot_bars(
        axes[1],
        labels,
        [100 * r[col[com_key]] for r in rows],
        ylabel="COM (% of plans comfortable)",
        title="HUGSIM comfort (higher is better)",
        baseline=100 * float(np.mean(a["com_before"])),
        colors=colors,
        fmt="{:.0f}",
    )
    plot_bars(
        axes[2],
        labels,
        [100 * r[col[dade_key]] for r in rows],
        ylabel="dADE (cm)",
        title="dADE vs the recorded future (negative = closer)",
        colors=colors,
        fmt="{:+.1f}",
    )
    fig.suptitle(f"{title}: {windows} real windows x {samples} emulated samples")
    fig.tight_layout()
    return fig


def _loop_episodes(log, scales: Sequence[float], config: closed_loop.LoopConfig, seed: int):
    """One episode per noise scale, without and with ECO (two compiled, vmapped calls)."""
    scene = closed_loop.Scene(*(jnp.asarray(a) for a in closed_loop.scene_from_log(log)))
    profiles = [closed_loop.scaled_profile(s) for s in scales]
    stacked = emulate.EmulatorProfile(*(jnp.asarray(v) for v in zip(*profiles, strict=True)))
    key = jax.random.key(seed)
    out = {}
    for eco_on in (False, True):
        cfg = dataclasses.replace(config, use_eco=eco_on)

        def one(profile, cfg=cfg):
            return closed_loop.run_episode(scene, key, profile, PAPER_WEIGHTS, cfg)

        ep = jax.jit(jax.vmap(one))(stacked)
        out[eco_on] = closed_loop.Episode(*(np.asarray(a) for a in ep))
    return scene, out


def _base_deficit(log, scale: float, samples: int) -> float:
    w = _windows(log, stride=1.0)
    raw = emulate.emulate_batch(
        jax.random.key(0), jnp.asarray(w.future), samples, closed_loop.scaled_profile(scale), dt=DT
    )
    hist, mask = _with_samples(w.history, samples), _with_samples(w.history_mask, samples)
    return float(np.mean(metrics.deficit(raw, hist, mask, DT)))


def _fig_closed_loop(logs, outdir: Path, quick: bool) -> list[Path]:
    log = closed_loop.moving_logs(logs)[0]
    scales = (0.5, 1.0, 2.0) if quick else (0.25, 0.5, 1.0, 1.5, 2.0, 3.0)
    cfg = closed_loop.LoopConfig(max_steps=12 if quick else 40)
    scene, eps = _loop_episodes(log, scales, cfg, seed=0)
    names = [f"x{s:g}" for s in scales]
    fig, axes = _subplots(1, 2, figsize=(12, 4.2))
    plot_paired_bars(
        axes[0],
        names,
        eps[False].score,
        eps[True].score,
        ylabel="HD-style score (RC x mean step score)",
        title="closed-loop score per emulator noise scale",
    )
    plot_paired_bars(
        axes[1],
        names,
        eps[False].com,
        eps[True].com,
        ylabel="COM (fraction of steps)",
        title="per-step HUGSIM comfort",
    )
    for ax in axes:
        ax.set_xlabel("emulator noise scale (x EmulatorProfile())")
    fig.suptitle(
        f"Log-replay closed loop on {log.name}: {cfg.max_steps} steps of 0.25 s, "
        "seed 0 (no drivable-area term)"
    )
    fig.tight_layout()
    paths = [_save(fig, outdir / "closed_loop_scores.png")]

    base = [_base_deficit(log, s, 2 if quick else 4) for s in scales]
    fig, ax = _subplots(1, 1, figsize=(6, 4.4))
    plot_law(
        ax,
        base,
        eps[True].score - eps[False].score,
        names,
        ylabel="HD-style score with ECO - without",
        title="Deficit law (the paper's Fig. 5)",
    )
    paths.append(_save(fig, outdir / "deficit_law.png"))

    i = int(np.argmax(eps[True].score - eps[False].score))
    fig, ax = _subplots(1, 1, figsize=(8, 6))
    rollouts = {
        "without ECO": (eps[False].poses[i], eps[False].steps[i]),
        "with ECO": (eps[True].poses[i], eps[True].steps[i]),
    }
    plot_birdseye(
        ax,
        scene,
        rollouts,
        title=f"{log.name}, noise {names[i]}: score {eps[False].score[i]:.3f} "
        f"-> {eps[True].score[i]:.3f}",
    )
    paths.append(_save(fig, outdir / "closed_loop_birdseye.png"))
    return paths


def make_figures(outdir: str | Path, *, quick: bool = False) -> list[Path]:
    """Compute every figure on the bundled nuScenes sample and write it as a PNG.

    Args:
        outdir: the directory (created if missing).
        quick: smaller batches, shorter episodes and fewer tuning steps (for tests); the
            figures keep their layout.

    Returns:
        The PNG files written, in the order of the module docstring.
    """
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    logs = io.load_sample()
    paths = [_fig_quickstart(logs, outdir, quick), _fig_where_errors(logs, outdir, quick)]
    paths.append(_fig_weight_sweep(logs, outdir, quick))
    paths += _fig_ablations(logs, outdir, quick)
    paths += _fig_closed_loop(logs, outdir, quick)
    return paths
