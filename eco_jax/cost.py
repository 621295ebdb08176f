"""ECO's objective: smoothness S, turn penalty C and deviation D over the extended trajectory.

Notation (ECO, Sec. III)
    z = (h_-K .. h_0, x_0 .. x_{N-1}), rows z_i = (p_i, theta_i), p_i = (x_i, y_i)
    S(z) = sum_i ||p_{i+2} - 2 p_{i+1} + p_i||^2 + wrap(theta_{i+2} - 2 theta_{i+1} + theta_i)^2
           over every consecutive triple of rows that exist                           (m^2, rad^2)
    c_i  = (p_i - p_{i-1}) x (p_{i+1} - p_i)                     2-D cross product   (m^2)
    C(z) = sum_i 1_i (|c_i| - c0)^2
    1_i  = [|c_i| > c0] [|p_i - p_{i-1}| > l0] [|p_{i+1} - p_i| > l0]
           over interior rows with both neighbours present; c0 = 0.5 m^2, l0 = 0.1 m    (m^4)
    D(x, x0) = sum_{i=0}^{N-1} ||p_i - p0_i||^2 + wrap(theta_i - theta0_i)^2           (m^2, rad^2)
    J = w_s S + w_c C + w_d D,  defaults w_s = 3, w_c = 8, w_d = 0.05

Every term is written once as a residual; the scalar is the sum of squares, and Gauss-Newton
stacks sqrt(w) * r (``residuals``).
"""

from typing import NamedTuple

import jax.numpy as jnp

from ._types import Array, Bool, Float, Scalar, ScalarLike
from .boundary import Boundary, Problem, apply_pins, make_problem, pin_penalty
from .trajectory import as_poses, extended, triple_mask, wrap

TURN_THRESHOLD = 0.5  # m^2: c0, the cross product below which a turn is free
MIN_TURN_SEGMENT = 0.1  # m: l0, both segments must be longer for the turn penalty to count


class Weights(NamedTuple):
    """ECO weights (a pytree: vmap a grid of them, differentiate through them)."""

    w_s: ScalarLike = 3.0  # smoothness S
    w_c: ScalarLike = 8.0  # turn penalty C
    w_d: ScalarLike = 0.05  # deviation D


def smoothness_residual(z: Float[Array, "M 3"], mask: Bool[Array, "M-2"]) -> Float[Array, "M-2 3"]:
    """Second differences of positions and wrapped headings, zero where `mask` is False.

    Args:
        z: extended trajectory (x, y, theta).
        mask: True for triples (z_i, z_{i+1}, z_{i+2}) that count.

    Returns:
        Residuals r_i = (p_{i+2} - 2 p_{i+1} + p_i, wrap(theta_{i+2} - 2 theta_{i+1} + theta_i)).
    """
    d2 = z[2:] - 2.0 * z[1:-1] + z[:-2]
    d2 = jnp.concatenate([d2[:, :2], wrap(d2[:, 2:])], axis=1)
    return jnp.where(mask[:, None], d2, jnp.zeros_like(d2))


def smoothness(z: Float[Array, "M 3"], mask: Bool[Array, "M-2"]) -> Scalar:
    """Smoothness cost S (m^2 + rad^2); see ``smoothness_residual``."""
    return jnp.sum(smoothness_residual(z, mask) ** 2)


def turn_penalty_residual(z: Float[Array, "M 3"], mask: Bool[Array, "M-2"]) -> Float[Array, "M-2"]:
    """Gated excess cross product 1_i (|c_i| - c0) at interior rows i = 1 .. M-2.

    Args:
        z: extended trajectory (only positions are used).
        mask: True where the triple (z_{i-1}, z_i, z_{i+1}) exists.

    Returns:
        Residuals, metres^2; zero where the gate is closed.
    """
    a = z[1:-1, :2] - z[:-2, :2]
    b = z[2:, :2] - z[1:-1, :2]
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    long_a = jnp.sum(a**2, axis=1) > MIN_TURN_SEGMENT**2
    long_b = jnp.sum(b**2, axis=1) > MIN_TURN_SEGMENT**2
    excess = jnp.abs(cross) - TURN_THRESHOLD
    gate = mask & long_a & long_b & (excess > 0)
    return jnp.where(gate, excess, jnp.zeros_like(excess))


def turn_penalty(z: Float[Array, "M 3"], mask: Bool[Array, "M-2"]) -> Scalar:
    """Turn penalty C (m^4); see ``turn_penalty_residual``."""
    return jnp.sum(turn_penalty_residual(z, mask) ** 2)


def deviation_residual(x: Float[Array, "N 3"], ref: Float[Array, "N 3"]) -> Float[Array, "N 3"]:
    """Deviation from the policy's plan: (p_i - p0_i, wrap(theta_i - theta0_i))."""
    d = x - ref
    return jnp.concatenate([d[:, :2], wrap(d[:, 2:])], axis=1)


def deviation(x: Float[Array, "N 3"], ref: Float[Array, "N 3"]) -> Scalar:
    """Deviation cost D (m^2 + rad^2)."""
    return jnp.sum(deviation_residual(x, ref) ** 2)


class Terms(NamedTuple):
    """The three unweighted terms of one plan."""

    smoothness: Scalar
    turn_penalty: Scalar
    deviation: Scalar


def _z_and_mask(x: Float[Array, "N 3"], problem: Problem) -> tuple[Array, Array, Array]:
    xp = apply_pins(x, problem)
    z = extended(problem.anchor, xp)
    valid = jnp.concatenate([problem.anchor_valid, jnp.ones(x.shape[:1], bool)])
    return xp, z, triple_mask(valid)


def terms(x: Float[Array, "N 3"], problem: Problem) -> Terms:
    """Evaluate S, C, D at plan poses `x` (pinned rows taken from the problem)."""
    xp, z, mask = _z_and_mask(x, problem)
    return Terms(smoothness(z, mask), turn_penalty(z, mask), deviation(xp, problem.ref))


def eco_objective(x: Float[Array, "N 3"], problem: Problem, weights: Weights) -> Scalar:
    """The paper's objective J = w_s S + w_c C + w_d D at plan poses `x` (pins applied)."""
    t = terms(x, problem)
    return weights.w_s * t.smoothness + weights.w_c * t.turn_penalty + weights.w_d * t.deviation


def solver_objective(x: Float[Array, "N 3"], problem: Problem, weights: Weights) -> Scalar:
    """J plus the pin penalty: what the solvers minimise; equals J wherever pins hold."""
    return eco_objective(x, problem, weights) + pin_penalty(x, problem)


def residuals(x: Float[Array, "N 3"], problem: Problem, weights: Weights) -> Float[Array, "R"]:
    """Stacked weighted residuals r with sum(r**2) == solver_objective(x, problem, weights).

    Layout: sqrt(w_s) S-residuals (M-2, 3), sqrt(w_c) C-residuals (M-2,), sqrt(w_d) D-residuals
    (N, 3), sqrt(0.5) pin residuals (N, 3), flattened; R = 4 (M - 2) + 6 N.
    """
    xp, z, mask = _z_and_mask(x, problem)
    pin = jnp.where(problem.pinned[:, None], x - problem.ref, jnp.zeros_like(x))
    parts = [
        jnp.sqrt(weights.w_s) * smoothness_residual(z, mask).ravel(),
        jnp.sqrt(weights.w_c) * turn_penalty_residual(z, mask),
        jnp.sqrt(weights.w_d) * deviation_residual(xp, problem.ref).ravel(),
        jnp.sqrt(0.5) * pin.ravel(),
    ]
    return jnp.concatenate([jnp.ravel(p) for p in parts])


def objective(
    poses: Float[Array, "N d"],
    plan0_poses: Float[Array, "N d"],
    history: Float[Array, "K 3"] | None = None,
    history_mask: Bool[Array, "K"] | None = None,
    weights: Weights = Weights(),
    boundary: Boundary = Boundary(),
) -> Scalar:
    """ECO's objective J of one candidate plan, as the paper defines it.

    Pinned rows (the endpoint, and x_0 for ``start="first_waypoint"``) are taken from
    `plan0_poses`: the constraint holds by construction.

    Args:
        poses: (N, 3) candidate plan (x, y, theta), or (N, 2) with derived headings.
        plan0_poses: (N, 3) or (N, 2) the policy's plan x0.
        history: (K, 3) executed poses h_-K..h_-1, oldest first, ego frame; None for none.
        history_mask: (K,) True where a history pose exists; None for all.
        weights: (w_s, w_c, w_d).
        boundary: start / end conditions.

    Returns:
        Scalar J, dtype of `poses`.
    """
    ref = as_poses(plan0_poses)
    problem = make_problem(ref, history, history_mask, boundary)
    return eco_objective(as_poses(poses), problem, weights)
