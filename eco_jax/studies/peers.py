"""The rows every study shows beside ECO's own variants: Autoware's QP smoother, ECO's presets.

Rows (the names the tables print)

    autoware_qp          Autoware's QP trajectory smoother, end free (its default,
                         ``qp_smoother.END_FREE``); it ignores the history and any guard
    autoware_qp_pinned   the same with the endpoint fixed (``qp_smoother.END_PINNED``)
    eco:<name>           ECO under ``config.PRESETS[name]``: the preset's own weights, turn penalty,
                         boundary, solver and guard, at the study's dt, dtype and deficit limits

Time per plan (the tables' ``ms_per_plan``): ``timing.warm_ms_per_plan`` of the method's own call
over the study's plans (its second, warm call; scoring excluded), so ECO and its peers are timed
on the same footing. ``side_by_side`` lists a table's methods ("eco", "eco:<name>", the QP
forms that fit the period) and ``apply`` runs one of them timed. The QP smoother resamples the
plan at its ``time_step`` (0.1 s): at a waypoint period that is not a whole multiple of it, a
study has no QP rows (``qp_fits``).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import qp_smoother
from ..config import PRESETS, RefineConfig
from ..qp_smoother import AutowareQPConfig
from ..refine import refine
from ..status import Status
from .timing import warm_ms_per_plan

QP_NAMES = tuple(qp_smoother.PEERS)  # ("autoware_qp", "autoware_qp_pinned")


class Timed(NamedTuple):
    """A method's output on a batch of plans, and its warm time per plan.

    Attributes:
        poses: (..., N, 3) the plans it returned.
        status: (...,) int ``Status`` codes (``CONVERGED`` for the QP smoother: an exact solve).
        ms_per_plan: warm wall time of the call per plan, ms.
    """

    poses: jax.Array
    status: jax.Array
    ms_per_plan: float


def preset_rows() -> dict[str, RefineConfig]:
    """{"eco:<name>": preset} for every ``config.PRESETS`` entry, in its order."""
    return {f"eco:{name}": preset for name, preset in PRESETS.items()}


def at_study(preset: RefineConfig, base: RefineConfig) -> RefineConfig:
    """`preset` at a study's waypoint period, dtype and deficit limits (those of `base`)."""
    return preset.replace(dt=base.dt, dtype=base.dtype, limits=base.limits)


def qp_fits(qp: AutowareQPConfig, dt: float) -> bool:
    """Whether the waypoint period `dt` (s) is a whole multiple of the smoother's time step."""
    try:
        qp_smoother.substeps(dt, qp.time_step)
    except ValueError:
        return False
    return True


def qp_note(dt: float) -> tuple:
    """The note a study prints when it leaves the QP rows out at `dt` (empty when it does not)."""
    if all(qp_fits(qp, dt) for qp in qp_smoother.PEERS.values()):
        return ()
    return (
        f"autoware_qp rows left out: dt = {dt:g} s is not a whole multiple of the QP smoother's "
        f"{qp_smoother.END_FREE.time_step:g} s resampling step",
    )


def smooth_timed(plans: jax.Array, qp: AutowareQPConfig, dt: float) -> Timed:
    """Autoware's QP smoother on (..., N, 3) plans (``qp_smoother.smooth``), timed warm."""
    count = max(1, plans.size // (plans.shape[-1] * plans.shape[-2]))
    poses, ms = warm_ms_per_plan(qp_smoother.smooth, plans, plans=count, config=qp, dt=dt)
    status = jnp.full(plans.shape[:-2], int(Status.CONVERGED), jnp.int32)
    return Timed(poses, status, ms)


def refine_timed(plans: jax.Array, history, history_mask, config: RefineConfig) -> Timed:
    """``refine`` of (..., N, 3) plans with their history under `config`, timed warm."""
    count = max(1, plans.size // (plans.shape[-1] * plans.shape[-2]))
    res, ms = warm_ms_per_plan(refine, plans, history, history_mask, plans=count, config=config)
    return Timed(res.poses, res.status, ms)


Method = RefineConfig | AutowareQPConfig


def side_by_side(eco: RefineConfig, *, dt: float) -> dict[str, Method]:
    """{"eco": `eco`}, every preset at `eco`'s dt, dtype and limits ("eco:<name>"), and the
    ``qp_smoother.PEERS`` that fit the waypoint period `dt` (s), in that order."""
    presets = {name: at_study(p, eco) for name, p in preset_rows().items()}
    qps = {name: qp for name, qp in qp_smoother.PEERS.items() if qp_fits(qp, dt)}
    return {"eco": eco, **presets, **qps}


def apply(method: Method, plans, history, history_mask, *, dt: float) -> Timed:
    """One method on (..., N, 3) plans, timed warm.

    Args:
        method: a ``RefineConfig`` (applied at `dt`) or an ``AutowareQPConfig``.
        plans: (..., N, 3) plans, ego frame.
        history: (..., K, 3) executed poses (ECO's boundary; the QP smoother ignores it).
        history_mask: (..., K) bool.
        dt: the plans' period, s.

    Returns:
        ``Timed``: the poses, status codes and warm milliseconds per plan.

    Raises:
        TypeError: `method` is neither kind.
    """
    plans = jnp.asarray(plans)
    if isinstance(method, AutowareQPConfig):
        return smooth_timed(plans, method, dt)
    if isinstance(method, RefineConfig):
        return refine_timed(plans, history, history_mask, method.replace(dt=dt))
    raise TypeError(f"method must be a RefineConfig or an AutowareQPConfig, got {method!r}")
