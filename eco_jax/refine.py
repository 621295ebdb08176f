"""The one batched entry point: validate, flatten batch dims, pick dtype and solver, fall back.

``refine(plans, history, history_mask, config=RefineConfig(...))`` solves, for every plan in the
batch,

    x* = argmin_x  w_s S(z) + w_c C(z) + w_d D(x, x0)   s.t. pinned rows of x equal x0

(see ``cost``), started at the policy's plan x0. A solve that ends non-finite or above its starting
objective is reverted: the plan comes back unmodified, ``converged`` False, ``status`` says why
(``Status``). ``turn`` picks the turn-penalty variant of the objective ("paper", "scaled",
"none"; ``cost``). With ``guard="deficit"`` a refined plan whose kinematic deficit
(``metrics.deficit`` at `limits` and `dt`, history included) is above the input's is reverted
too (``Status.HARMFUL``), inside the same compiled call.
"""

import contextlib
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _aot, _checks, cost, runtime, solvers
from ._types import ArrayLike, check_real
from .boundary import Boundary, make_problem
from .config import UNSET, RefineConfig, merged
from .metrics.deficit import Limits, deficit
from .status import Status, messages
from .trajectory import as_poses

# status codes (res.status): ``Status`` members, kept under their old names
CONVERGED = Status.CONVERGED
MAX_STEPS = Status.MAX_ITERATIONS
NONFINITE = Status.NONFINITE
WORSE = Status.WORSE
HARMFUL = Status.HARMFUL
STATUS_NAMES = Status.names()


class RefineResult(NamedTuple):
    """Batched result of ``refine``; leading dims are those of the input plans.

    Attributes:
        plan: refined plan, same shape as the input (..., N, 2) or (..., N, 3).
        poses: (..., N, 3) refined (x, y, theta).
        objective: (...,) final objective J (the paper's, without the pin penalty).
        initial_objective: (...,) J of the input plan.
        iterations: (...,) int solver iterations.
        converged: (...,) bool, True when the solver converged and the result was kept.
        status: (...,) int, one of CONVERGED, MAX_STEPS, NONFINITE, WORSE, HARMFUL.
    """

    plan: ArrayLike
    poses: ArrayLike
    objective: ArrayLike
    initial_objective: ArrayLike
    iterations: ArrayLike
    converged: ArrayLike
    status: ArrayLike

    @property
    def message(self) -> np.ndarray:
        """``Status.message`` of every plan (a numpy array of str, the batch's shape)."""
        return messages(self.status)


def _guard(ref, x, j0, j1, conv, status, hist, mask, dt, limits, d):
    """guard="deficit": revert the rows whose refined plan has a higher deficit than the input.

    The deficit is that of the plan as returned: poses for (N, 3) input, positions (headings
    derived, as ``metrics.deficit`` does for (N, 2) plans) for (N, 2) input.
    """
    before = deficit(ref[..., :d], hist, mask, dt, limits)
    after = deficit(x[..., :d], hist, mask, dt, limits)
    harm = after > before
    x = jnp.where(harm[:, None, None], ref, x)
    return x, jnp.where(harm, j0, j1), conv & ~harm, jnp.where(harm, HARMFUL, status)


def refine(
    plans: ArrayLike,
    history: ArrayLike | None = None,
    history_mask: ArrayLike | None = None,
    *,
    config: RefineConfig | None = None,
    weights: cost.Weights = UNSET,
    boundary: Boundary = UNSET,
    dt: float = UNSET,
    solver: solvers.SolverConfig | str = UNSET,
    dtype: str | None = UNSET,
    turn: str = UNSET,
    guard: str | None = UNSET,
    limits: str | Limits = UNSET,
) -> RefineResult:
    """Refine a batch of plans with ECO.

    The keyword shortcuts after `config` override its field of the same name for this call
    (``RefineConfig`` documents each).

    Args:
        plans: (..., N, 2) positions or (..., N, 3) poses (x, y, theta) in the ego frame (x
            forward, y left, current pose at the origin), metres / radians, N >= 3.
        history: (..., K, 3) executed poses h_-K..h_-1 (oldest first, ego frame), or (K, 3) shared
            by the whole batch, or None (only h_0 is anchored).
        history_mask: (..., K) bool, True where a history pose exists (episode start); None = all.
        config: the options as one ``RefineConfig`` (default: ``RefineConfig()``).
        weights: overrides ``config.weights`` (``cost.Weights``; each leaf a scalar or of the
            plans' batch shape).
        boundary: overrides ``config.boundary`` (``Boundary(start, end)``).
        dt: overrides ``config.dt``, the waypoint period in seconds.
        solver: overrides ``config.solver`` (a ``GaussNewtonConfig`` or ``LbfgsConfig``; "lm" or
            "lbfgs" for their defaults).
        dtype: overrides ``config.dtype`` ("float64", "float32", or None for the input's
            floating dtype).
        turn: overrides ``config.turn``, the turn-penalty variant ("paper", "scaled", "none").
        guard: overrides ``config.guard`` (None, or "deficit" to revert plans whose kinematic
            deficit rose).
        limits: overrides ``config.limits``, the guard's motion limits (a ``Limits`` or a preset
            name).

    Returns:
        RefineResult with arrays of the input's kind (numpy in, numpy out; JAX in, JAX out).

    Raises:
        ValueError: bad shapes, N < 3, mismatched batch shapes, non-finite values (naming the
            argument, its shape and the first offending batch index), bad weights or dt, an
            unknown option, or an input that is not a real numeric array (object, string,
            complex or bool dtype, a ragged or None-holding list; naming the argument).
    """
    config = merged(
        config, weights=weights, boundary=boundary, dt=dt, solver=solver, dtype=dtype,
        turn=turn, guard=guard, limits=limits,
    )  # fmt: skip
    as_numpy = not isinstance(plans, jax.Array)
    traced = _checks.is_traced(plans, history, history_mask, *config.weights)
    plans, history, history_mask = _arrays(plans, history, history_mask, as_numpy, traced)
    _checks.check_inputs(plans, history, history_mask, config.weights, config.dt)
    dtype = config.dtype
    if dtype is None or traced:
        kind = jnp.asarray(plans).dtype
        dtype = kind if jnp.issubdtype(kind, jnp.floating) else "float32"
    with precision(dtype):
        out = _refine(plans, history, history_mask, config, dtype)
    if as_numpy and not traced:  # traced weights with numpy plans: a traced result
        # np.asarray per leaf: at B = 1 several times cheaper than jax.device_get, which
        # dominated the closed-loop latency (bench/results/2026-12-22-solver-docstring-history.md)
        out = RefineResult(*(np.asarray(a) for a in out))
    return out


def _arrays(plans, history, history_mask, as_numpy: bool, traced: bool) -> tuple:
    """Check the kind of each array (before any cast: np.asarray(mask, bool) would turn an
    object mask into a valid-looking one), then make concrete inputs numpy or keep them JAX."""
    plans = check_real(plans, "plans")
    history = None if history is None else check_real(history, "history")
    if history_mask is not None:
        history_mask = check_real(history_mask, "history_mask", mask=True)
    if traced:
        return plans, history, history_mask
    if as_numpy:
        plans = np.asarray(plans)
        history = None if history is None else np.asarray(history)
    mask = None if history_mask is None else np.asarray(history_mask, bool)
    return plans, history, mask


def precision(dtype):
    """A context in which `dtype` arrays keep their precision: x64 on for "float64" when the
    caller has not enabled it, else nothing (refine, ``Refiner`` and the adapters use it)."""
    x64 = np.dtype(dtype) == np.float64 and not jax.config.jax_enable_x64
    return jax.enable_x64(True) if x64 else contextlib.nullcontext()


def program_args(plans, history, history_mask, weights, dtype, dt, limits) -> tuple:
    """The array arguments of ``batch_program`` (plans, history, history_mask, weights, dt,
    limits), cast to `dtype`: what ``refine`` compiles for (bench/compile_time.py stages it)."""
    # host-side conversion for concrete inputs (numpy, or JAX arrays in host memory, read as
    # numpy views): the jit call then transfers everything at once. Eager jnp casts cost about
    # 0.2 ms each, and made a B = 1 refine of JAX arrays 3x slower than of numpy arrays.
    host = isinstance(plans, np.ndarray) or _on_host(plans)
    xp = np if host and not _checks.is_traced(history, history_mask, *weights) else jnp
    plans = xp.asarray(plans, dtype)
    history = xp.zeros((0, 3), dtype) if history is None else xp.asarray(history, dtype)
    if history_mask is None:
        history_mask = xp.ones(history.shape[-2:-1], bool)
    w = cost.Weights(*(xp.asarray(v, dtype) for v in weights))
    dt = xp.asarray(dt, dtype)
    lim = Limits(*(xp.asarray(v, dtype) for v in limits))
    return plans, history, xp.asarray(history_mask, bool), w, dt, lim


# Flat batch sizes that ``refine`` compiles for: a call of B plans runs in the smallest bucket
# >= B (padding rows are zero plans, and on the LM work queue they never take a lane: ``count``),
# a larger batch in chunks of the largest. A process so compiles at most len(BUCKETS) programs
# per (N, K, plan columns, dtype, options), whatever batch sizes it sees; a bucket costs memory
# and the padding's share of the vectorised set-up, not solve time (bench/cold_start.py).
BUCKETS = (1, 8, 64, 512, 4096)


def bucket(b: int) -> int:
    """The compiled batch size a flat batch of `b` plans runs in (``BUCKETS``)."""
    return next((size for size in BUCKETS if b <= size), BUCKETS[-1])


class Flat(NamedTuple):
    """``batch_program``'s per-plan arguments, batch flattened to (B, ...), host arrays."""

    plans: np.ndarray  # (B, N, D)
    history: np.ndarray  # (B, K, 3)
    history_mask: np.ndarray  # (B, K)
    weights: cost.Weights  # each (B,)


def flatten(plans, history, history_mask, weights) -> Flat:
    batch, k = plans.shape[:-2], history.shape[-2]
    b = math.prod(batch)
    return Flat(
        np.asarray(plans).reshape((b,) + plans.shape[-2:]),
        np.broadcast_to(np.asarray(history), batch + (k, 3)).reshape(b, k, 3),
        np.broadcast_to(np.asarray(history_mask), batch + (k,)).reshape(b, k),
        cost.Weights(*(np.broadcast_to(np.asarray(v), batch).reshape(b) for v in weights)),
    )


def padded(flat: Flat, start: int, size: int) -> Flat:
    """Rows start .. start + size of `flat`, zero rows past its end (a zero plan with a zero
    history is its own optimum: every term and its gradient vanish)."""

    def rows(a):
        part = a[start : start + size]
        pad = np.zeros((size - len(part),) + a.shape[1:], a.dtype)
        return np.concatenate([part, pad]) if len(pad) else part

    return Flat(*(rows(a) for a in flat[:3]), cost.Weights(*(rows(v) for v in flat.weights)))


def _on_host(x) -> bool:
    """A concrete JAX array on one CPU device: numpy can view it without a copy."""
    if not isinstance(x, jax.Array) or _checks.is_traced(x):
        return False
    devices = x.sharding.device_set
    return len(devices) == 1 and next(iter(devices)).platform == "cpu"


def _sharded(plans) -> bool:
    """True for a jax array laid out over more than one device (``stream``'s mesh): refine then
    keeps the caller's shapes and layout instead of padding into a bucket on the host."""
    return isinstance(plans, jax.Array) and len(plans.sharding.device_set) > 1


def solve_bucketed(flat: Flat, solve) -> RefineResult:
    """Run `flat` (B plans) in bucket-sized chunks: ``solve(chunk, count)`` solves one padded
    chunk (a compiled ``batch_program``); returns the B rows of its results, host arrays."""
    b = len(flat.plans)
    size = bucket(b)
    parts = []
    for start in range(0, max(b, 1), size):
        count = min(size, b - start)
        out = solve(padded(flat, start, size), np.asarray(count, np.int32))
        parts.append([np.asarray(a)[:count] for a in out])
    return RefineResult(*(np.concatenate(p) if len(parts) > 1 else p[0] for p in zip(*parts)))


def _refine(plans, history, history_mask, config: RefineConfig, dtype) -> RefineResult:
    args = program_args(
        plans, history, history_mask, config.weights, dtype, config.dt, config.limits
    )
    statics = config.statics
    if _checks.is_traced(*jax.tree.leaves(args)) or _sharded(args[0]):  # the caller's layout
        return batch_program(*args, **statics)
    batch = args[0].shape[:-2]
    aot = runtime.aot_cache_dir()  # None unless the caller opted into the cache

    def solve(chunk, count):
        dyn = (*chunk, *args[4:])
        call = _aot.compiled(batch_program, dyn, {"count": count}, static=statics, cache_dir=aot)
        return call(*dyn, count=count)

    out = solve_bucketed(flatten(*args[:4]), solve)
    out = RefineResult(*(a.reshape(batch + a.shape[1:]) for a in out))
    return out if isinstance(plans, np.ndarray) else RefineResult(*jax.device_put(tuple(out)))


@jax.jit(static_argnames=("boundary", "config", "turn", "deviation", "guard"))
def batch_program(
    plans, history, history_mask, weights, dt, limits, boundary, config, turn, guard,
    count=None, deviation="fixed",
) -> RefineResult:  # fmt: skip
    """Flatten the batch, solve every plan (``solvers.solve``), restore the batch shape: one
    compiled call, pre- and post-processing included, so a B = 1 call pays one dispatch.

    `count` (an int32 scalar, or None for all) is how many leading plans of the flat batch are
    real: on the batched LM the rest never take a column (``refine``'s bucket padding).
    """
    batch, n, d = plans.shape[:-2], plans.shape[-2], plans.shape[-1]
    b = math.prod(batch)
    k = history.shape[-2]
    ref = as_poses(plans).reshape(b, n, 3)
    hist = jnp.broadcast_to(history, batch + (k, 3)).reshape(b, k, 3)
    mask = jnp.broadcast_to(history_mask, batch + (k,)).reshape(b, k)
    w = cost.Weights(*(jnp.broadcast_to(v, batch).reshape(b) for v in weights))
    problems = jax.vmap(lambda r, h, m: make_problem(r, h, m, boundary, dt=dt))(ref, hist, mask)
    w = cost.effective_weights(problems, w, deviation)
    x, j1, j0, steps, conv, status = solvers.solve(ref, problems, w, config, turn=turn, count=count)
    if guard == "deficit":
        x, j1, conv, status = _guard(ref, x, j0, j1, conv, status, hist, mask, dt, limits, d)
    poses = x.reshape(batch + (n, 3))
    # pinned rows are the input's rows bit for bit (apply_pins selects them)
    plan = poses if d == 3 else poses[..., :2]
    return RefineResult(
        plan=plan,
        poses=poses,
        objective=j1.reshape(batch),
        initial_objective=j0.reshape(batch),
        iterations=steps.reshape(batch),
        converged=conv.reshape(batch),
        status=status.reshape(batch),
    )
