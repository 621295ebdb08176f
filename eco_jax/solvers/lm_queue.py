"""Levenberg-Marquardt over a whole batch as a work queue: every lane busy until the queue is empty.

Notation
    job j            one LM run: plan p_j from start s_j (the policy's plan, or ``relaxed_start``
                     for a plan whose relaxed headings differ from its own by > ``RELAXED_GAP``)
    J                number of jobs: B plans + the flagged second starts (dynamic, <= 2 B)
    lanes L          static; each loop trip applies one ``gauss_newton.update`` to L jobs (vmap)
    refill           a lane whose job converged or hit ``maxiter`` writes its result back and takes
                     the next queued job (its state from ``gauss_newton.init``, computed for all
                     jobs up front in one vectorised call)
    answer of p      the lower final objective of its jobs (ties to a converged one), then a
                     zero-iteration ``gauss_newton.solve`` from it: the implicit gradient

Why (measured, bench/RESULTS.md): vmap of a while loop runs every member to the slowest one's
iteration count; ``lax.map`` over chunks of 8 still pays each chunk's slowest plan (median 5,
95th percentile 24 iterations on real-log plans), and running both starts for every plan doubles
the work. Here the lane-iterations are about the sum of the jobs' own iteration counts plus one
drain at the end, and the second start only runs where it can matter: on 1,368 real-log plans the
relaxed start won only where the two heading paths differed by more than 1.2 rad (20 % of plans
differ by more than 0.5 rad; agreement with scipy was unchanged with this filter).

The iterations themselves are never differentiated: the solve from the answer (``maxiter=0``)
carries the implicit gradient of ``gauss_newton.solve``.
"""

import dataclasses

import jax
import jax.numpy as jnp
from jax import lax

from .. import cost
from .._types import Array, Float
from ..boundary import Problem
from ..trajectory import wrap
from . import gauss_newton as gn
from ._result import SolverResult

RELAXED_GAP = 0.5  # rad: a second start runs where max |wrap(relaxed - own heading)| exceeds it
LANES = 64


def _take(tree, idx):
    return jax.tree.map(lambda a: a[idx], tree)


def _put(tree, idx, new):
    """tree[idx] = new, rows with idx out of range dropped."""
    return jax.tree.map(lambda a, b: a.at[idx].set(b, mode="drop"), tree, new)


def solve_batch(
    x0: Float[Array, "B N 3"],
    problems: Problem,
    weights: cost.Weights,
    config: gn.GaussNewtonConfig,
    lanes: int | None = None,
) -> SolverResult:
    """Minimise ``cost.solver_objective`` for every plan of a batch (results as ``vmap(solve)``).

    Args:
        x0: (B, N, 3) initial plans (the policies' plans).
        problems: batched ECO problems (leading dim B on every leaf).
        weights: ECO weights, each leaf (B,).
        config: LM settings (``multistart`` adds the filtered second starts).
        lanes: jobs advanced together per loop trip (default ``LANES``; at most the number of
            jobs).

    Returns:
        SolverResult with leading dim B; ``num_steps`` is the larger count of a plan's jobs.
        Differentiable (implicitly) with respect to `problems` and `weights`.
    """
    b = x0.shape[0]
    sg = lax.stop_gradient
    xs, probs, ws = sg(x0), jax.tree.map(sg, problems), jax.tree.map(sg, weights)
    plan_of = jnp.arange(b)
    starts = xs
    n_jobs = jnp.asarray(b)
    if config.multistart:
        relaxed = jax.vmap(gn.relaxed_start)(xs, probs, ws)
        gap = jnp.max(jnp.abs(wrap(relaxed[..., 2] - xs[..., 2])), axis=-1)
        flag = gap > RELAXED_GAP
        order = jnp.argsort(~flag, stable=True)  # flagged plans first
        plan_of = jnp.concatenate([plan_of, order])
        starts = jnp.concatenate([xs, relaxed[order]])
        n_jobs = b + jnp.sum(flag)
    total = starts.shape[0]  # static: B or 2 B (jobs >= n_jobs are never run)
    lanes = min(LANES if lanes is None else lanes, total)
    state0 = jax.vmap(gn.init, in_axes=(0, 0, 0, None))(
        starts, _take(probs, plan_of), _take(ws, plan_of), config
    )

    def done(s):
        return s.converged | (s.num_steps >= config.maxiter)

    lane_job = jnp.arange(lanes)
    carry = (
        starts,  # out_x: each job's current / final x
        state0,  # out_state
        lane_job,
        _take(starts, lane_job),
        _take(state0, lane_job),
        jnp.asarray(lanes),  # next queued job
    )

    def active(lane_job):
        return lane_job < n_jobs

    def cond(c):
        _, _, lane_job, _, lane_s, _ = c
        return jnp.any(active(lane_job) & ~done(lane_s))

    def body(c):
        out_x, out_s, lane_job, lane_x, lane_s, nxt = c
        live = active(lane_job)
        job = jnp.minimum(lane_job, total - 1)
        pl = plan_of[job]
        x, s = jax.vmap(gn.update, in_axes=(0, 0, 0, 0, None))(
            lane_x, lane_s, _take(probs, pl), _take(ws, pl), config
        )
        fin = live & done(s)
        out_x = _put(out_x, jnp.where(fin, lane_job, total), x)
        out_s = _put(out_s, jnp.where(fin, lane_job, total), s)
        # refill finished lanes with the next queued jobs, in lane order
        new_job = nxt + jnp.cumsum(fin) - 1
        take = fin & (new_job < n_jobs)
        lane_job = jnp.where(fin, jnp.where(take, new_job, total), lane_job)
        src = jnp.minimum(new_job, total - 1)

        def pick(fresh, cur):
            return jnp.where(take.reshape((-1,) + (1,) * (cur.ndim - 1)), fresh, cur)

        lane_x = pick(starts[src], x)
        lane_s = jax.tree.map(pick, _take(state0, src), s)
        return out_x, out_s, lane_job, lane_x, lane_s, nxt + jnp.sum(fin)

    # jobs already converged at their start finish on their first trip (update freezes them)
    out_x, out_s, lane_job, lane_x, lane_s, _ = lax.while_loop(cond, body, carry)
    # lanes that ended the loop unfinished (cap reached, or converged) hold their last state
    out_x = _put(out_x, lane_job, lane_x)
    out_s = _put(out_s, lane_job, lane_s)

    if config.multistart:
        ran = jnp.arange(total) < n_jobs
        score = jnp.where(ran, gn.start_score(out_s.value, out_s.converged), jnp.inf)
        second = b + jnp.argsort(order)  # job index of each plan's second start
        use2 = score[second] < score[:b]
        best = jnp.where(use2, second, jnp.arange(b))
        steps = jnp.maximum(out_s.num_steps[:b], jnp.where(ran[second], out_s.num_steps[second], 0))
    else:
        best, steps = jnp.arange(b), out_s.num_steps
    x_best, converged = out_x[best], out_s.converged[best]

    # the answer again, zero iterations: pins, value and the implicit gradient of gn.solve
    polish = dataclasses.replace(config, maxiter=0, multistart=False)
    res = jax.vmap(gn.solve, in_axes=(0, 0, 0, None))(x_best, problems, weights, polish)
    return res._replace(num_steps=steps, converged=converged)
