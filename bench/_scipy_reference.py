"""Independent numpy ECO objective with an analytic gradient, solved by scipy L-BFGS-B.

This is the paper's method (scipy.optimize.minimize, L-BFGS-B, analytic gradient, started at the
policy's plan x0, the pinned endpoint held fixed by optimising only the free rows). It is written
from the paper's definitions, without importing eco_jax, so the bench compares two independent
implementations of the same objective.

Notation
    z = (h_-K .. h_0, x_0 .. x_{N-1}) rows (x, y, theta); `valid` marks the rows that exist
    S = sum over triples of existing rows ||p_{i+2} - 2 p_{i+1} + p_i||^2 + wrap(d2 theta)^2
    C = sum over interior rows 1_i (|c_i| - 0.5)^2, c_i = (p_i - p_{i-1}) x (p_{i+1} - p_i),
        gate: |c_i| > 0.5 and both segments longer than 0.1 m
    D = sum_i ||p_i - p0_i||^2 + wrap(theta_i - theta0_i)^2
    J = w_s S + w_c C + w_d D
    turn="scaled" (eco_jax issue 16) replaces C by sum (f(|a_i|) f(|b_i|) (|phi_i| / dt -
        0.95))^2 where the implied yaw rate exceeds 0.95 rad/s, phi_i the angle from chord
        a = p_i - p_{i-1} to chord b = p_{i+1} - p_i, f(l) = l^4 / (l^4 + 0.2^4)
"""

import numpy as np
import scipy.optimize

C0 = 0.5  # m^2
L0 = 0.1  # m
W0 = 0.95  # rad/s, turn="scaled"
L1 = 0.2  # m, turn="scaled": the chord length where the penalty is half faded out


def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def objective_and_grad(z, valid, ref, n_anchor, weights, turn="paper", dt=0.5):
    """J and dJ/dz for the full extended trajectory z (M, 3)."""
    w_s, w_c, w_d = weights
    g = np.zeros_like(z)
    tri = valid[:-2] & valid[1:-1] & valid[2:]
    d2 = z[2:] - 2.0 * z[1:-1] + z[:-2]
    d2[:, 2] = _wrap(d2[:, 2])
    d2[~tri] = 0.0
    s = np.sum(d2**2)
    gs = 2.0 * w_s * d2
    g[:-2] += gs
    g[1:-1] -= 2.0 * gs
    g[2:] += gs
    a = z[1:-1, :2] - z[:-2, :2]
    b = z[2:, :2] - z[1:-1, :2]
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    aa, bb = np.sum(a**2, 1), np.sum(b**2, 1)
    long = tri & (aa > L0**2) & (bb > L0**2)
    if turn == "scaled":
        ok = tri & (aa > 0) & (bb > 0)
        phi = np.arctan2(cross, np.sum(a * b, 1))
        h = np.where(ok & (np.abs(phi) / dt > W0), np.abs(phi) / dt - W0, 0.0)
        fa, fb = aa**2 / (aa**2 + L1**4), bb**2 / (bb**2 + L1**4)
        e = fa * fb * h
        coef = 2.0 * w_c * e
        sg = np.sign(phi) / dt
        ha = np.stack([a[:, 1], -a[:, 0]], 1) * (sg / np.where(ok, aa, 1.0))[:, None]
        hb = np.stack([-b[:, 1], b[:, 0]], 1) * (sg / np.where(ok, bb, 1.0))[:, None]
        ga = (4.0 * aa * L1**4 / (aa**2 + L1**4) ** 2)[:, None] * a
        gb = (4.0 * bb * L1**4 / (bb**2 + L1**4) ** 2)[:, None] * b
        da = (coef * fb)[:, None] * (ga * h[:, None] + fa[:, None] * ha)
        db = (coef * fa)[:, None] * (gb * h[:, None] + fb[:, None] * hb)
    else:
        e = np.abs(cross) - C0
        gate = long & (e > 0)
        e = np.where(gate, e, 0.0)
        coef = 2.0 * w_c * e * np.sign(cross)
        da = coef[:, None] * np.stack([b[:, 1], -b[:, 0]], 1)
        db = coef[:, None] * np.stack([-a[:, 1], a[:, 0]], 1)
    c = np.sum(e**2)
    g[1:-1, :2] += da - db
    g[:-2, :2] -= da
    g[2:, :2] += db
    dev = z[n_anchor:] - ref
    dev[:, 2] = _wrap(dev[:, 2])
    d = np.sum(dev**2)
    g[n_anchor:] += 2.0 * w_d * dev
    return w_s * s + w_c * c + w_d * d, g


def solve(
    ref,
    history,
    history_mask,
    weights=(3.0, 8.0, 0.05),
    gtol=1e-5,
    maxiter=15000,
    turn="paper",
    dt=0.5,
):
    """Refine one plan with scipy L-BFGS-B (history start, pinned end).

    Args:
        ref: (N, 3) the policy's plan.
        history: (K, 3) executed poses, oldest first.
        history_mask: (K,) bool.
        weights: (w_s, w_c, w_d).
        gtol: scipy's ``gtol`` (projected gradient, inf-norm); ``ftol`` keeps its default.
        maxiter: iteration cap.
        turn: "paper" (the published C) or "scaled" (the implied yaw-rate hinge, period dt).

    Returns:
        (x, J, iterations): the refined plan (N, 3), its objective and scipy's iteration count.
    """
    ref = np.asarray(ref, float)
    k, n = history.shape[0], ref.shape[0]
    anchor = np.concatenate([np.where(history_mask[:, None], history, 0.0), np.zeros((1, 3))])
    valid = np.concatenate([history_mask, np.ones(1 + n, bool)])
    na = k + 1
    z = np.concatenate([anchor, ref])

    def fun(v):
        z[na : na + n - 1] = v.reshape(n - 1, 3)
        j, g = objective_and_grad(z, valid, ref, na, weights, turn, dt)
        return j, g[na : na + n - 1].ravel()

    res = scipy.optimize.minimize(
        fun,
        ref[:-1].ravel(),
        jac=True,
        method="L-BFGS-B",
        options={"gtol": gtol, "maxiter": maxiter},
    )
    x = ref.copy()
    x[:-1] = res.x.reshape(n - 1, 3)
    z[na : na + n - 1] = x[:-1]
    return x, float(objective_and_grad(z, valid, ref, na, weights, turn, dt)[0]), int(res.nit)


def solve_all(plans, history, history_mask, turn="paper"):
    """Solve every plan one at a time: (J (B,), iterations (B,), seconds per plan (B,))."""
    import time

    out, times = [], []
    for i in range(len(plans)):
        t0 = time.perf_counter()
        out.append(solve(plans[i], history[i], history_mask[i], turn=turn))
        times.append(time.perf_counter() - t0)
    return (
        np.array([o[1] for o in out]),
        np.array([o[2] for o in out]),
        np.array(times),
    )


if __name__ == "__main__":  # a process of its own: no JAX thread pool next to the scipy loop
    import sys

    src, dst, turn = sys.argv[1], sys.argv[2], sys.argv[3]
    with np.load(src) as d:
        j, it, t = solve_all(d["plans"], d["hist"], d["mask"], turn)
    np.savez(dst, j=j, it=it, t=t)
