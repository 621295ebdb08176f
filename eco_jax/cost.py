"""ECO's objective: smoothness S, turn penalty C and deviation D over the extended trajectory.

Notation (ECO, Sec. III)

    z = (h_-K .. h_0, x_0 .. x_{N-1}), rows z_i = (p_i, theta_i), p_i = (x_i, y_i)
    S(z) = sum_i ||p_{i+2} - 2 p_{i+1} + p_i||^2 + wrap(theta_{i+2} - 2 theta_{i+1} + theta_i)^2
           over every consecutive triple of rows that exist                           (m^2, rad^2)
    a_i  = p_i - p_{i-1},  b_i = p_{i+1} - p_i        the chords around interior row i   (m)
    c_i  = a_i x b_i                                  2-D cross product                  (m^2)
    C(z) = sum_i 1_i (|c_i| - c0)^2
    1_i  = [|c_i| > c0] [|a_i| > l0] [|b_i| > l0]
           over interior rows with both neighbours present; c0 = 0.5 m^2, l0 = 0.1 m    (m^4)
    D(x, x0) = sum_{i=0}^{N-1} ||p_i - p0_i||^2 + wrap(theta_i - theta0_i)^2           (m^2, rad^2)
    J = w_s S + w_c C + w_d D,  defaults w_s = 3, w_c = 8, w_d = 0.05

Turn-penalty variants (``turn``, a static option carried down from ``refine``):

    "paper"   C above, the published objective (the default).
    "scaled"  the implied yaw-rate hinge, with dt the waypoint period (``Problem.dt``, s):
              phi_i   = atan2(c_i, a_i . b_i)        turn angle between the chords  (rad)
              omega_i = |phi_i| / dt                 implied yaw rate of the triple (rad/s)
              r_i     = f(|a_i|) f(|b_i|) max(omega_i - omega0, 0)                 (rad/s)
              C_s(z)  = sum_i r_i^2                                                (rad^2/s^2)
              f(l)    = l^4 / (l^4 + l1^4)           fades r out on chords below l1 = 0.2 m
                        (f = 0.06 at 0.1 m, 0.5 at l1, 0.94 at 0.4 m, > 0.999 from 1.2 m)
              omega0 = 0.95 rad/s, the "paper" limits' yaw-rate bound (``metrics.deficit``).
    "none"    no turn term at all (w_c is ignored).

Why "scaled": the paper's c_i = |a_i| |b_i| sin(phi_i) is in m^2 and grows like
a_lat v dt^3 on a constant arc, so its fixed gate c0 penalises every ordinary turn at urban or
highway speed, and shortening a chord (braking) is the cheapest way to lower it: feasible arcs
got a kinematic deficit (``studies.envelope`` maps where). What the turn penalty is for is a kink
that a vehicle cannot follow; the chords of a constant-yaw-rate arc turn by exactly omega dt, so
phi_i / dt is the yaw rate the triple implies, independent of the speed and of dt, and the hinge
opens only where it breaks the same yaw-rate bound the deficit checks: every feasible arc is left
to S and D. Unlike sin(phi_i) (and c_i) the turn angle is monotone up to a full reversal, so a
waypoint spike that doubles back is penalised most, not least. The fade f replaces the paper's
hard chord gate [|a|, |b| > l0]: the chord angles of a near-stationary plan are noise, but a hard
gate on a penalty of up to 5 rad/s is a cliff the solver can use (real-log plans parked a chord
at exactly l0 and hit the iteration cap; with f all converge). r_i is smooth in the chords
wherever the hinge is open (f kills atan2's singularity at a zero chord), so the LM model and the
implicit gradients hold there. l1 = 0.2 m (0.4 m/s at dt = 0.5 s) is the fade length tried whose
slowest plans (stopping, chords sliding through the fade) took the fewest LM iterations.

The variants were compared with w_c = 8 on feasible arcs, the recorded futures of the shared
logs, noisy emulated plans and a controller-burden replay: "paper" raised the deficit of feasible
arcs, "scaled" did not, and no turn term measurably beat "none" on the deficit, ADE or the burden
replay; the alternatives tried (a hinge on sin(phi_i); a hinge on the implied lateral
acceleration) matched "scaled". So "scaled" is the turn term that cannot distort a feasible plan,
and "none" is an equally documented choice. The numbers, and those behind l1 and the fade:
bench/results/2026-12-22-solver-docstring-history.md; each variant's throughput:
``bench/refine_throughput.py --turns``.

Deviation weight (``deviation``, a static option like ``turn``):

    "fixed"     w_d as given, the same for every plan (the paper; the default).
    "adaptive"  w_d' = clip(w_s kappa / (R - R_0), w_d, 10 w_s) per plan, where
                R = S(z0) / #triples is the policy plan's own roughness (its smoothness term per
                counted triple, history anchored), R_0 = 0.05 and kappa = 1/6 (m^2 + rad^2).

Why "adaptive": J is the negative log posterior of a plan whose waypoints are the truth plus
noise of variance s_n^2 under a prior on the truth's second differences of variance s_a^2, when
w_d / w_s = s_a^2 / s_n^2 (both per coordinate). One fixed ratio is right for one noise level
only: the paper's 60:1 smooths a clean plan (a recorded future moved 0.26 m, ADE) as hard as a
noisy one, and a ratio that keeps clean plans leaves noise in. Each plan carries its own
estimate: its roughness is R = R_drive + 12 s_n^2 (i.i.d. noise on both coordinates), with
R_drive the roughness of real driving, so s_a^2 / s_n^2 = 6 R_0 / (R - R_0) taking R_0 = the
median roughness of the recorded futures of the training logs (0.054, so R_0 = 0.05). That gives
kappa = 6 R_0 = 0.3; measured on the training logs' noisy and recorded plans, half of it (1/6)
kept recorded futures within 0.04 m and cut noise best (correlated policy noise is smoother than
i.i.d. noise, so R under-reads it). The floor w_d keeps the paper's weight as the least
deviation weight, the cap keeps a plan already smoother than real driving (R <= R_0) nearly
where it is. Headings count in R as in S (1 rad^2 per m^2), so a plan whose headings swing (a
near-standing noisy plan) is smoothed even when its positions barely move. The measurements:
bench/results/2026-12-22-peer-smoother.md; ``docs/peers.md``.

Every term is written once as a residual; the scalar is the sum of squares, and Gauss-Newton
stacks sqrt(w) * r (``residuals``). Each turn variant also gives its residual's analytic partials
with respect to the chords (``turn_parts``, ``turn_curvature``), elementwise over any leading
shape, so that the per-plan and the batch-last Levenberg-Marquardt backends build the same
Jacobian (and the same curvature) by hand.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._types import Array, Bool, Float, Scalar, ScalarLike
from .boundary import Boundary, Problem, apply_pins, make_problem, pin_penalty
from .trajectory import DEFAULT_DT, as_poses, extended, triple_mask, wrap

TURN_THRESHOLD = 0.5  # m^2: c0, the cross product below which a turn is free
MIN_TURN_SEGMENT = 0.1  # m: l0, both segments must be longer for the turn penalty to count
MAX_TURN_RATE = 0.95  # rad/s: omega0, the implied yaw rate below which a turn is free ("scaled")
TURN_FADE = 0.2  # m: l1, the chord length at which the "scaled" penalty is half faded out
TURNS = ("paper", "scaled", "none")  # the turn-penalty variants (module docstring)
DEVIATIONS = ("fixed", "adaptive")  # how w_d is set (module docstring, "Deviation weight")
ROUGHNESS_FLOOR = 0.05  # m^2 + rad^2 per triple: R_0, real driving's roughness (median, logs)
ADAPTIVE_GAIN = 1.0 / 6.0  # m^2 + rad^2: kappa, w_d = w_s kappa / (R - R_0)
ADAPTIVE_CAP = 10.0  # w_d <= ADAPTIVE_CAP w_s


def check_deviation(deviation: str) -> str:
    """Validate a deviation-weight mode; raise ValueError naming the choices."""
    if deviation not in DEVIATIONS:
        raise ValueError(f"deviation must be one of {DEVIATIONS}, got {deviation!r}")
    return deviation


def check_turn(turn: str) -> str:
    """Validate a turn-penalty variant name; raise ValueError naming the choices."""
    if turn not in TURNS:
        raise ValueError(f"turn must be one of {TURNS}, got {turn!r}")
    return turn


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


class TurnParts(NamedTuple):
    """A turn variant's residual and its partials w.r.t. the chords, elementwise (shape S).

    Attributes:
        resid: (*S) the residual, zero where the gate is closed (no sqrt(w_c) factor).
        d_a: (2, *S) d resid / d a (a = p_i - p_{i-1}), components (x, y) first.
        d_b: (2, *S) d resid / d b (b = p_{i+1} - p_i).
    """

    resid: Float[Array, "*S"]
    d_a: Float[Array, "2 *S"]
    d_b: Float[Array, "2 *S"]


class TurnCurvature(NamedTuple):
    """Second partials of a turn residual w.r.t. the chords, gate held fixed (shape S).

    Attributes:
        h_aa: (2, 2, *S) d^2 resid / d a d a.
        h_ab: (2, 2, *S) d^2 resid / d a_k d b_l at [k, l].
        h_bb: (2, 2, *S) d^2 resid / d b d b.
    """

    h_aa: Float[Array, "2 2 *S"]
    h_ab: Float[Array, "2 2 *S"]
    h_bb: Float[Array, "2 2 *S"]


def _chords_gate(a, b, mask):
    """(cross, dot, |a|^2, |b|^2, long) of chords a, b (2, *S); `long` = mask and both > l0."""
    cross = a[0] * b[1] - a[1] * b[0]
    dot = a[0] * b[0] + a[1] * b[1]
    aa = a[0] ** 2 + a[1] ** 2
    bb = b[0] ** 2 + b[1] ** 2
    long = mask & (aa > MIN_TURN_SEGMENT**2) & (bb > MIN_TURN_SEGMENT**2)
    return cross, dot, aa, bb, long


def _turn_angle(cross, dot, ok):
    """phi = atan2(c, a . b) with the double-where: zero chords never reach atan2's 0 / 0."""
    one, zero = jnp.ones_like(dot), jnp.zeros_like(dot)
    phi = jnp.arctan2(jnp.where(ok, cross, zero), jnp.where(ok, dot, one))
    return jnp.where(ok, phi, zero)


class _Scaled(NamedTuple):
    """Pieces of the "scaled" residual r = f_a f_b h (``turn_parts``), each of shape S; zero
    where the gate (h > 0) is closed, so every product below is."""

    h: Array  # |phi| / dt - omega0 where positive, rad/s
    sig: Array  # sign(phi) / dt where the gate is open, 1/s
    fa: Array  # f(|a|) = s_a^2 / (s_a^2 + l1^4)
    fb: Array
    dfa: Array  # f_a' = d f / d s_a = 2 s_a l1^4 / (s_a^2 + l1^4)^2, 1/m^2
    dfb: Array
    dfa_s: Array  # f_a' / s_a = 2 l1^4 / (s_a^2 + l1^4)^2
    dfb_s: Array
    d2fa: Array  # f_a'' = 2 l1^4 (l1^4 - 3 s_a^2) / (s_a^2 + l1^4)^3
    d2fb: Array
    ka: Array  # f_a / s_a = s_a / (s_a^2 + l1^4): f_a dphi/da = ka (a_y, -a_x), finite at 0
    kb: Array
    k5a: Array  # f_a / s_a^2 = 1 / (s_a^2 + l1^4)
    k5b: Array


def _scaled_terms(a, b, mask, dt, cross, dot, aa, bb) -> _Scaled:
    if dt is None:
        raise ValueError("turn='scaled' needs the waypoint period dt (Problem.dt)")
    zero = jnp.zeros_like(cross)
    ok = mask & (aa > 0) & (bb > 0)
    phi = _turn_angle(cross, dot, ok)
    excess = jnp.abs(phi) / dt - MAX_TURN_RATE
    gate = ok & (excess > 0)
    l4 = TURN_FADE**4

    def fade(s):  # f, f', f' / s, f'', f / s, f / s^2 of s = |v|^2
        den = s**2 + l4
        d1_s = 2.0 * l4 / den**2
        return s**2 / den, s * d1_s, d1_s, d1_s * (l4 - 3.0 * s**2) / den, s / den, 1.0 / den

    fa, dfa, dfa_s, d2fa, ka, k5a = fade(aa)
    fb, dfb, dfb_s, d2fb, kb, k5b = fade(bb)
    h = jnp.where(gate, excess, zero)
    sig = jnp.where(gate, jnp.sign(phi), zero) / dt
    return _Scaled(h, sig, fa, fb, dfa, dfb, dfa_s, dfb_s, d2fa, d2fb, ka, kb, k5a, k5b)


def turn_parts(
    a: Float[Array, "2 *S"],
    b: Float[Array, "2 *S"],
    mask: Bool[Array, "*S"],
    dt: ScalarLike | None,
    turn: str,
) -> TurnParts:
    """The turn residual of variant `turn` at chords (a, b), with its analytic partials.

    "paper": r = 1 (|c| - c0), dr/da = s (b_y, -b_x), dr/db = s (-a_y, a_x), s = 1 sign(c).
    "scaled": r = f_a f_b h, h = |phi| / dt - omega0 where positive (the gate), phi =
    angle(b) - angle(a), f_a = f(|a|) = s_a^2 / (s_a^2 + l1^4), s_a = |a|^2 (f_b alike):
    dr/da = f_b (2 f_a' h a + sigma s_a / (s_a^2 + l1^4) (a_y, -a_x)), f_a' = df/ds_a
    = 2 s_a l1^4 / (s_a^2 + l1^4)^2, sigma = sign(phi) / dt; dr/db = f_a (2 f_b' h b
    + sigma s_b / (s_b^2 + l1^4) (-b_y, b_x)). Every coefficient stays finite at a zero chord.

    Args:
        a: (2, *S) chords p_i - p_{i-1}, metres, components first.
        b: (2, *S) chords p_{i+1} - p_i.
        mask: (*S) True where the triple exists.
        dt: waypoint period, seconds (read by "scaled" only; broadcasts against S).
        turn: "paper" or "scaled" ("none" has no residual).

    Returns:
        TurnParts; "paper" residuals in m^2, "scaled" in rad/s.
    """
    cross, dot, aa, bb, long = _chords_gate(a, b, mask)
    zero = jnp.zeros_like(cross)
    if turn == "paper":
        excess = jnp.abs(cross) - TURN_THRESHOLD
        gate = long & (excess > 0)
        sgn = jnp.where(gate, jnp.sign(cross), zero)
        return TurnParts(
            jnp.where(gate, excess, zero),
            sgn[None] * jnp.stack([b[1], -b[0]]),
            sgn[None] * jnp.stack([-a[1], a[0]]),
        )
    if turn == "scaled":
        t = _scaled_terms(a, b, mask, dt, cross, dot, aa, bb)
        pa, pb = jnp.stack([a[1], -a[0]]), jnp.stack([-b[1], b[0]])
        d_a = (t.fb * 2.0 * t.dfa * t.h)[None] * a + (t.fb * t.sig * t.ka)[None] * pa
        d_b = (t.fa * 2.0 * t.dfb * t.h)[None] * b + (t.fa * t.sig * t.kb)[None] * pb
        return TurnParts(t.fa * t.fb * t.h, d_a, d_b)
    raise ValueError(f"turn_parts: turn must be 'paper' or 'scaled', got {turn!r}")


def turn_curvature(
    a: Float[Array, "2 *S"],
    b: Float[Array, "2 *S"],
    mask: Bool[Array, "*S"],
    dt: ScalarLike | None,
    turn: str,
) -> TurnCurvature:
    """Second partials of the turn residual (``turn_parts``) w.r.t. the chords, gate fixed.

    "paper": c is bilinear, so only h_ab = s [[0, 1], [-1, 0]] is nonzero.
    "scaled": r = f_a f_b h with phi = angle(b) - angle(a) (``turn_parts``), so
    h_aa = f_b (h Hess f_a + grad f_a grad_a h^T + grad_a h grad f_a^T + f_a Hess_a h),
    h_bb alike, h_ab = h grad f_a grad f_b^T + f_b grad f_a grad_b h^T + f_a grad_a h grad f_b^T,
    where Hess f_a = 4 f_a'' a a^T + 2 f_a' I, Hess_a h = -sigma H(a), Hess_b h = sigma H(b) and
    H(v) = [[2 v_x v_y, v_y^2 - v_x^2], [v_y^2 - v_x^2, -2 v_x v_y]] / |v|^4 is the Hessian of
    angle(v); every product is formed with finite coefficients (``_Scaled``).
    """
    cross, dot, aa, bb, long = _chords_gate(a, b, mask)
    zero, one = jnp.zeros_like(cross), jnp.ones_like(cross)
    zeros = jnp.zeros((2, 2) + cross.shape, cross.dtype)
    if turn == "paper":
        excess = jnp.abs(cross) - TURN_THRESHOLD
        sgn = jnp.where(long & (excess > 0), jnp.sign(cross), zero)
        h_ab = jnp.stack([jnp.stack([zero, sgn]), jnp.stack([-sgn, zero])])
        return TurnCurvature(zeros, h_ab, zeros)
    if turn == "scaled":
        t = _scaled_terms(a, b, mask, dt, cross, dot, aa, bb)
        pa, pb = jnp.stack([a[1], -a[0]]), jnp.stack([-b[1], b[0]])  # the chords' normals

        def v2(k):  # (S,) -> (1, S), against (2, S)
            return k[None]

        def m2(k):  # (S,) -> (1, 1, S), against (2, 2, S)
            return k[None, None]

        def outer(u, v):  # (2, S) x (2, S) -> (2, 2, S)
            return u[:, None] * v[None, :]

        def hess_f(v, d1, d2):  # Hessian of f(|v|^2): 4 f'' v v^T + 2 f' I
            eye = jnp.stack([jnp.stack([one, zero]), jnp.stack([zero, one])])
            return m2(4.0 * d2) * outer(v, v) + m2(2.0 * d1) * eye

        def angle_hessian(v, k):  # Hess(angle(v)) |v|^4 k
            xy, d = 2.0 * v[0] * v[1] * k, (v[1] ** 2 - v[0] ** 2) * k
            return jnp.stack([jnp.stack([xy, d]), jnp.stack([d, -xy])])

        # f_a h = f_a (|phi| / dt - omega0): Hess = h Hess f_a + grad f_a grad h^T + its
        # transpose + f_a Hess h, with grad h = sigma pa / s_a and Hess h = -sigma Hess angle(a)
        cross_a = outer(v2(2.0 * t.dfa_s) * a, pa)  # grad f_a (pa / s_a)^T, finite
        cross_b = outer(v2(2.0 * t.dfb_s) * b, pb)
        h_aa = m2(t.fb) * (
            m2(t.h) * hess_f(a, t.dfa, t.d2fa)
            + m2(t.sig) * (cross_a + jnp.swapaxes(cross_a, 0, 1))
            - m2(t.sig) * angle_hessian(a, t.k5a)
        )
        h_bb = m2(t.fa) * (
            m2(t.h) * hess_f(b, t.dfb, t.d2fb)
            + m2(t.sig) * (cross_b + jnp.swapaxes(cross_b, 0, 1))
            + m2(t.sig) * angle_hessian(b, t.k5b)
        )
        grad_fa, grad_fb = v2(2.0 * t.dfa) * a, v2(2.0 * t.dfb) * b
        h_ab = (
            m2(t.h) * outer(grad_fa, grad_fb)
            + outer(grad_fa, v2(t.sig * t.kb) * pb)  # grad f_a (f_b grad_b h)^T
            + outer(v2(t.sig * t.ka) * pa, grad_fb)  # (f_a grad_a h) grad f_b^T
        )
        return TurnCurvature(h_aa, h_ab, h_bb)
    raise ValueError(f"turn_curvature: turn must be 'paper' or 'scaled', got {turn!r}")


def _chords(z: Float[Array, "M 3"]) -> tuple[Array, Array]:
    """Chords a = p_i - p_{i-1}, b = p_{i+1} - p_i at interior rows, each (2, M-2)."""
    p = z[:, :2].T
    return p[:, 1:-1] - p[:, :-2], p[:, 2:] - p[:, 1:-1]


def turn_penalty_residual(z: Float[Array, "M 3"], mask: Bool[Array, "M-2"]) -> Float[Array, "M-2"]:
    """Gated excess cross product 1_i (|c_i| - c0) at interior rows i = 1 .. M-2.

    Args:
        z: extended trajectory (only positions are used).
        mask: True where the triple (z_{i-1}, z_i, z_{i+1}) exists.

    Returns:
        Residuals, metres^2; zero where the gate is closed.
    """
    return turn_parts(*_chords(z), mask, None, "paper").resid


def turn_penalty(z: Float[Array, "M 3"], mask: Bool[Array, "M-2"]) -> Scalar:
    """Turn penalty C (m^4); see ``turn_penalty_residual``."""
    return jnp.sum(turn_penalty_residual(z, mask) ** 2)


def scaled_turn_residual(
    z: Float[Array, "M 3"], mask: Bool[Array, "M-2"], dt: ScalarLike
) -> Float[Array, "M-2"]:
    """Excess implied yaw rate f(|a_i|) f(|b_i|) max(|phi_i| / dt - omega0, 0) ("scaled").

    Args:
        z: extended trajectory (only positions are used).
        mask: True where the triple (z_{i-1}, z_i, z_{i+1}) exists.
        dt: waypoint period, seconds.

    Returns:
        Residuals, rad/s; zero where the hinge is closed (and faded out on chords below l1).
    """
    return turn_parts(*_chords(z), mask, dt, "scaled").resid


def scaled_turn_penalty(z: Float[Array, "M 3"], mask: Bool[Array, "M-2"], dt: ScalarLike) -> Scalar:
    """Scale-aware turn penalty C_s (rad^2/s^2); see ``scaled_turn_residual``."""
    return jnp.sum(scaled_turn_residual(z, mask, dt) ** 2)


def turn_residual(
    z: Float[Array, "M 3"], mask: Bool[Array, "M-2"], dt: ScalarLike | None, turn: str
) -> Float[Array, "T"]:
    """The turn residuals of variant `turn`: (M-2,) for "paper" / "scaled", (0,) for "none"."""
    check_turn(turn)
    if turn == "none":
        return jnp.zeros((0,), z.dtype)
    return turn_parts(*_chords(z), mask, dt, turn).resid


def deviation_residual(x: Float[Array, "N 3"], ref: Float[Array, "N 3"]) -> Float[Array, "N 3"]:
    """Deviation from the policy's plan: (p_i - p0_i, wrap(theta_i - theta0_i))."""
    d = x - ref
    return jnp.concatenate([d[:, :2], wrap(d[:, 2:])], axis=1)


def deviation(x: Float[Array, "N 3"], ref: Float[Array, "N 3"]) -> Scalar:
    """Deviation cost D (m^2 + rad^2)."""
    return jnp.sum(deviation_residual(x, ref) ** 2)


def roughness(problem: Problem) -> Scalar:
    """R: the policy plan's smoothness term per counted triple, S(z0) / #triples (m^2 + rad^2)."""
    _, z, mask = _z_and_mask(problem.ref, problem)
    return smoothness(z, mask) / jnp.maximum(jnp.sum(mask), 1)


def adaptive_weights(problem: Problem, weights: Weights) -> Weights:
    """`weights` with w_d set from the plan's own roughness (module docstring, "adaptive"):
    w_d' = clip(w_s kappa / (R - R_0), w_d, ADAPTIVE_CAP w_s)."""
    excess = jnp.maximum(roughness(problem) - ROUGHNESS_FLOOR, 1e-12)
    w_d = jnp.clip(weights.w_s * ADAPTIVE_GAIN / excess, weights.w_d, ADAPTIVE_CAP * weights.w_s)
    return weights._replace(w_d=w_d)


def effective_weights(problems: Problem, weights: Weights, deviation: str) -> Weights:
    """The weights a batch of problems (leading dim B) is solved with: `weights` ("fixed") or
    ``adaptive_weights`` per plan ("adaptive")."""
    if check_deviation(deviation) == "fixed":
        return weights
    return jax.vmap(adaptive_weights)(problems, weights)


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


def terms(x: Float[Array, "N 3"], problem: Problem, *, turn: str = "paper") -> Terms:
    """Evaluate S, C, D at plan poses `x` (pinned rows taken from the problem).

    `turn` picks the turn term (module docstring): C for "paper", C_s for "scaled" (reads
    ``problem.dt``), 0 for "none".
    """
    xp, z, mask = _z_and_mask(x, problem)
    c = jnp.sum(turn_residual(z, mask, problem.dt, turn) ** 2)
    return Terms(smoothness(z, mask), c, deviation(xp, problem.ref))


def problem_objective(
    x: Float[Array, "N 3"], problem: Problem, weights: Weights, *, turn: str = "paper"
) -> Scalar:
    """ECO's objective J = w_s S + w_c C + w_d D at plan poses `x` on a prepared ``Problem``
    (pins applied): what ``refine`` reports and its revert rule compares. ``objective`` is the
    same J from raw arrays; ``penalized_objective`` adds the pin penalty the solvers need.

    `turn` picks the turn term ("paper": the published C; "scaled"; "none": no turn term, w_c
    ignored).
    """
    t = terms(x, problem, turn=turn)
    j = weights.w_s * t.smoothness + weights.w_d * t.deviation
    return j if turn == "none" else j + weights.w_c * t.turn_penalty


def penalized_objective(
    x: Float[Array, "N 3"], problem: Problem, weights: Weights, *, turn: str = "paper"
) -> Scalar:
    """J plus the pin penalty: what the solvers minimise; equals J wherever pins hold."""
    return problem_objective(x, problem, weights, turn=turn) + pin_penalty(x, problem)


def residuals(
    x: Float[Array, "N 3"], problem: Problem, weights: Weights, *, turn: str = "paper"
) -> Float[Array, "R"]:
    """Stacked weighted residuals r with sum(r**2) == penalized_objective(x, problem, weights).

    Layout: sqrt(w_s) S-residuals (M-2, 3), sqrt(w_c) turn residuals (M-2,) (absent for
    ``turn="none"``), sqrt(w_d) D-residuals (N, 3), sqrt(0.5) pin residuals (N, 3), flattened;
    R = 4 (M - 2) + 6 N (3 (M - 2) + 6 N without a turn term).
    """
    xp, z, mask = _z_and_mask(x, problem)
    pin = jnp.where(problem.pinned[:, None], x - problem.ref, jnp.zeros_like(x))
    parts = [
        jnp.sqrt(weights.w_s) * smoothness_residual(z, mask).ravel(),
        jnp.sqrt(weights.w_c) * turn_residual(z, mask, problem.dt, turn),
        jnp.sqrt(weights.w_d) * deviation_residual(xp, problem.ref).ravel(),
        jnp.sqrt(0.5) * pin.ravel(),
    ]
    if turn == "none":
        del parts[1]
    return jnp.concatenate([jnp.ravel(p) for p in parts])


def objective(
    poses: Float[Array, "N d"],
    plan0_poses: Float[Array, "N d"],
    history: Float[Array, "K 3"] | None = None,
    history_mask: Bool[Array, "K"] | None = None,
    weights: Weights = Weights(),
    boundary: Boundary = Boundary(),
    *,
    turn: str = "paper",
    dt: ScalarLike = DEFAULT_DT,
) -> Scalar:
    """ECO's objective J of one candidate plan, as the paper defines it (or a turn variant).

    Pinned rows (the endpoint, and x_0 for ``start="first_waypoint"``) are taken from
    `plan0_poses`: the constraint holds by construction.

    Args:
        poses: (N, 3) candidate plan (x, y, theta), or (N, 2) with derived headings.
        plan0_poses: (N, 3) or (N, 2) the policy's plan x0.
        history: (K, 3) executed poses h_-K..h_-1, oldest first, ego frame; None for none.
        history_mask: (K,) True where a history pose exists; None for all.
        weights: (w_s, w_c, w_d).
        boundary: start / end conditions.
        turn: "paper" (default, the published C), "scaled" (the implied yaw-rate hinge) or
            "none" (no turn term); see the module docstring.
        dt: waypoint period, seconds (read by ``turn="scaled"`` only).

    Returns:
        Scalar J, dtype of `poses`.
    """
    check_turn(turn)
    ref = as_poses(plan0_poses)
    problem = make_problem(ref, history, history_mask, boundary, dt=dt)
    return problem_objective(as_poses(poses), problem, weights, turn=turn)
