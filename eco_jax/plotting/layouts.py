"""Layouts: one matplotlib ``Figure`` per study result, built from the ``panels``.

Each ``*_figure`` function takes what a study returns (``eco_jax.studies``) and lays its panels
out; none computes anything beyond picking what to show. Figures are built without pyplot
(``Figure``), so the caller's backend is left alone and nothing is shown; a notebook displays a
returned figure.

Layouts (study result -> figure; the ECO paper's counterpart)

    ``quickstart_figure``   PlanExamples   raw vs refined plans of the worst windows (Fig. 6)
    ``horizon_figure``      HorizonRates   collision and violation rate by index (Fig. 3a / 3b)
    ``sweep_figure``        WeightMap      deficit, dADE and COM over (w_c, w_d)
    ``study_figure``        StudyResult    deficit, COM, dADE bars per variant (Table II, Fig. 6)
    ``scores_figure``       NoiseScan      closed-loop score and COM per noise scale
    ``law_figure``          NoiseScan      base deficit vs closed-loop gain (Fig. 5)
    ``birdseye_figure``     NoiseScan      one rollout pair, without and with ECO (the teaser)
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure

from ..studies import HorizonRates, NoiseScan, PlanExamples, StudyResult, WeightMap
from .panels import (
    ECO,
    MEAN,
    OTHER,
    RAW,
    plot_bars,
    plot_birdseye,
    plot_heatmap,
    plot_law,
    plot_paired_bars,
    plot_plan,
    plot_rates,
)

SWEEP_PANELS = (  # WeightMap.cells key, title, colour-bar label, cmap, cell format, (vmin, vmax)
    ("deficit_after", "deficit after ECO", "% of waypoints", "magma_r", "{:.1f}", (0.0, None)),
    ("dade", "dADE (refined - raw)", "cm, negative = closer to the log", "viridis", "{:+.1f}",
     (None, None)),
    ("com_after", "HUGSIM COM after ECO", "% of plans comfortable", "viridis", "{:.0f}",
     (0.0, 100.0)),
)  # fmt: skip
STUDY_PANELS = (  # table column, arrays key of the raw plans' value, y label, title, format
    ("deficit", "deficit_before", "deficit (% of waypoints)", "kinematic deficit (lower is better)",
     "{:.1f}"),
    ("com", "com_before", "COM (% of plans comfortable)", "HUGSIM comfort (higher is better)",
     "{:.0f}"),
    ("dade_m", None, "dADE (cm)", "dADE vs the recorded future (negative = closer)", "{:+.1f}"),
)  # fmt: skip
STUDY_ECO = ("eco", "history+pinned")  # ECO's rows, with "eco:<preset>" (drawn in ECO's colour)
SCORES_PANELS = (  # Episode field, y label, title
    ("score", "HD-style score (RC x mean step score)", "closed-loop score per noise scale"),
    ("com", "COM (fraction of steps)", "per-step HUGSIM comfort"),
)


def _subplots(nrows: int, ncols: int, *, figsize: tuple[float, float]):
    """A pyplot-free Figure and its axes (a single Axes when 1 x 1, else an array)."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols)


def _scale_names(scan: NoiseScan) -> list[str]:
    return [f"x{s:g}" for s in scan.scales]


def quickstart_figure(examples: PlanExamples) -> Figure:
    """Raw vs refined plans of (up to four) windows, violating waypoints ringed, on a 2 x 2 grid."""
    fig, axes = _subplots(2, 2, figsize=(11, 7.5))
    for i, ax in enumerate(axes.ravel()[: examples.raw.shape[0]]):
        before, after = int(examples.viol_raw[i].sum()), int(examples.viol_refined[i].sum())
        plot_plan(
            ax,
            examples.raw[i],
            examples.refined[i],
            examples.history[i],
            examples.history_mask[i],
            future=examples.future[i],
            viol_raw=examples.viol_raw[i],
            viol_refined=examples.viol_refined[i],
            legend=i == 0,
            title=f"{examples.log_name}, t = {examples.t_now[i]:.1f} s: violating waypoints "
            f"{before} -> {after}",
        )
    fig.suptitle(
        "ECO on real nuScenes windows (emulated generative plans, paper limits; y stretched)"
    )
    fig.tight_layout()
    return fig


def horizon_figure(rates: HorizonRates) -> Figure:
    """(a) waypoint-collision and (b) violation rate by horizon index, one line per variant."""
    colors = dict(zip(rates.violation, (RAW, MEAN, ECO), strict=True))
    fig, (ax_c, ax_v) = _subplots(1, 2, figsize=(11, 4))
    plot_rates(ax_c, rates.collision, dt=rates.dt, ylabel="waypoint-collision rate", colors=colors,
               title="(a) ego box at a waypoint overlaps a logged agent")  # fmt: skip
    plot_rates(ax_v, rates.violation, dt=rates.dt, ylabel="violation rate", colors=colors,
               title="(b) waypoint breaks a motion limit (paper limits)")  # fmt: skip
    fig.suptitle(
        f"Where errors arise: {rates.windows} real windows x {rates.samples} emulated samples"
    )
    fig.tight_layout()
    return fig


def sweep_figure(
    wmap: WeightMap, marks: Mapping[str, tuple[float, float]], *, note: str = ""
) -> Figure:
    """The weight map's three heatmaps (deficit, dADE, COM after ECO, in %, cm, %).

    Args:
        wmap: ``studies.weight_map`` output.
        marks: label -> (w_c, w_d) points to mark (at the map's w_s), e.g. the paper's weights
            and a ``studies.tuned_point``.
        note: appended to the title (e.g. how the tuned point was fitted).

    Returns:
        The Figure (one row of three panels).
    """
    fig, axes = _subplots(1, 3, figsize=(16, 4.6))
    for ax, (key, title, unit, cmap, fmt, (vmin, vmax)) in zip(axes, SWEEP_PANELS, strict=True):
        plot_heatmap(ax, 100.0 * wmap.cells[key], wmap.w_c, wmap.w_d, xlabel="w_c (turn penalty)",
                     ylabel="w_d (deviation)", title=f"{title} (w_s = {wmap.w_s:g})",
                     cbar_label=unit, marks=marks, cmap=cmap, fmt=fmt, vmin=vmin,
                     vmax=vmax)  # fmt: skip
    fig.tight_layout()
    title = f"Weight sweep on {wmap.windows} real windows x {wmap.samples} emulated samples"
    fig.suptitle(f"{title}; {note}" if note else title, y=1.02)
    return fig


def _bar_label(name: str) -> str:
    return name.replace("+", "\n+ ") if "+" in name else name.replace("_", "\n")


def study_figure(result: StudyResult, title: str, windows: int, samples: int) -> Figure:
    """Deficit, COM and dADE bars of a boundary-ablation or operator-ladder ``StudyResult``.

    Args:
        result: ``studies.boundary_ablation`` or ``studies.operator_ladder`` output.
        title: the figure's title.
        windows: W, the real windows, for the title.
        samples: S, samples per window, for the title.

    Returns:
        The Figure (three panels; the raw plans' values dashed).
    """
    col = {c: i for i, c in enumerate(result.columns)}
    rows = [r for r in result.rows if r[0] not in ("base", "raw")]
    labels = [_bar_label(str(r[0])) for r in rows]
    colors = [ECO if r[0] in STUDY_ECO or str(r[0]).startswith("eco:") else OTHER for r in rows]
    fig, axes = _subplots(1, 3, figsize=(14, 4.2))
    for ax, (column, raw_key, ylabel, panel, fmt) in zip(axes, STUDY_PANELS, strict=True):
        baseline = None if raw_key is None else 100 * float(np.mean(result.arrays[raw_key]))
        plot_bars(ax, labels, [100 * r[col[column]] for r in rows], ylabel=ylabel, title=panel,
                  baseline=baseline, colors=colors, fmt=fmt)  # fmt: skip
    fig.suptitle(f"{title}: {windows} real windows x {samples} emulated samples")
    fig.tight_layout()
    return fig


def scores_figure(scan: NoiseScan) -> Figure:
    """Closed-loop HD-style score and per-step COM, without / with ECO, per noise scale."""
    names = _scale_names(scan)
    fig, axes = _subplots(1, 2, figsize=(12, 4.2))
    for ax, (field, ylabel, title) in zip(axes, SCORES_PANELS, strict=True):
        plot_paired_bars(ax, names, getattr(scan.without, field), getattr(scan.with_eco, field),
                         ylabel=ylabel, title=title)  # fmt: skip
        ax.set_xlabel("emulator noise scale (x EmulatorProfile())")
    fig.suptitle(
        f"Log-replay closed loop on {scan.log_name}: {scan.max_steps} steps of 0.25 s, "
        f"seed {scan.seed} (no drivable-area term)"
    )
    fig.tight_layout()
    return fig


def law_figure(scan: NoiseScan) -> Figure:
    """The deficit law of a noise scan: base deficit vs the closed-loop gain of ECO."""
    fig, ax = _subplots(1, 1, figsize=(6, 4.4))
    plot_law(ax, scan.base_deficit, scan.gain, _scale_names(scan), rho=scan.rho, p=scan.p,
             ylabel="HD-style score with ECO - without",
             title="Deficit law (the paper's Fig. 5)")  # fmt: skip
    return fig


def birdseye_figure(scan: NoiseScan, index: int | None = None) -> Figure:
    """One rollout pair of a noise scan, without and with ECO (default: the largest gain)."""
    i = int(np.argmax(scan.gain)) if index is None else index
    fig, ax = _subplots(1, 1, figsize=(8, 6))
    rollouts = {
        "without ECO": (scan.without.poses[i], scan.without.steps[i]),
        "with ECO": (scan.with_eco.poses[i], scan.with_eco.steps[i]),
    }
    plot_birdseye(
        ax,
        scan.scene,
        rollouts,
        title=f"{scan.log_name}, noise {_scale_names(scan)[i]}: score "
        f"{scan.without.score[i]:.3f} -> {scan.with_eco.score[i]:.3f}",
    )
    return fig
