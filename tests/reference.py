"""Independent numpy reference of ECO's objective and its analytic gradient (for tests only).

Written from the paper's definitions with explicit loops; it imports nothing from eco_jax.
Variables: the plan poses x (N, 3); anchored rows (history + h_0) and pinned plan rows fixed.
``turn`` picks the turn term: "paper" (the published C), "scaled" (the hinge on the implied yaw
rate |angle(b) - angle(a)| / dt against 0.95 rad/s, faded by f(|a|) f(|b|), f(l) = l^4 / (l^4 +
0.2^4), eco_jax issue 16) or "none".
"""

import numpy as np
import scipy.optimize

C0 = 0.5  # m^2
L0 = 0.1  # m
W0 = 0.95  # rad/s: the yaw-rate threshold of turn="scaled"
L1 = 0.2  # m: the chord length where turn="scaled" is half faded out


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def rows(x, x0, history, history_mask, start, end):
    """Rows of z as (pose, kind, exists); kind is 'anchor', 'pinned' or ('free', i)."""
    n = len(x0)
    out = []
    if start == "history":
        if history is not None:
            for h, ok in zip(
                history, history_mask if history_mask is not None else [True] * len(history)
            ):
                out.append((np.asarray(h, float), "anchor", ok))
        out.append((np.zeros(3), "anchor", True))
    for i in range(n):
        pinned = (i == n - 1 and end == "pinned") or (i == 0 and start == "first_waypoint")
        out.append(
            (
                np.asarray(x0[i] if pinned else x[i], float),
                "pinned" if pinned else ("free", i),
                True,
            )
        )
    return out


def _fade(v):
    """f(|v|) = |v|^4 / (|v|^4 + L1^4) and its gradient w.r.t. v."""
    q = float(v @ v) ** 2
    return q / (q + L1**4), 4.0 * (v @ v) * L1**4 / (q + L1**4) ** 2 * v


def _scaled_turn(a, b, dt):
    """(r, dr/da, dr/db) of the faded yaw-rate hinge at chords a, b, or None where it is closed."""
    if not (a @ a > 0 and b @ b > 0):
        return None
    phi = np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b)  # angle(b) - angle(a)
    rate = abs(phi) / dt
    if not rate > W0:
        return None
    s = np.sign(phi) / dt
    h = rate - W0
    dh_da = s * np.array([a[1], -a[0]]) / (a @ a)
    dh_db = s * np.array([-b[1], b[0]]) / (b @ b)
    (fa, dfa), (fb, dfb) = _fade(a), _fade(b)
    return fa * fb * h, fb * (dfa * h + fa * dh_da), fa * (dfb * h + fb * dh_db)


def objective_and_grad(
    x,
    x0,
    history=None,
    history_mask=None,
    w=(3.0, 8.0, 0.05),
    start="history",
    end="pinned",
    turn="paper",
    dt=0.5,
):
    """J and dJ/dx (N, 3) (zero on pinned rows)."""
    x = np.asarray(x, float).reshape(len(x0), 3)
    x0 = np.asarray(x0, float)
    w_s, w_c, w_d = w
    z = rows(x, x0, history, history_mask, start, end)
    m = len(z)
    grad = np.zeros_like(x)

    def add(row, g):
        kind = z[row][1]
        if isinstance(kind, tuple):
            grad[kind[1]] += g

    s = c = d = 0.0
    for i in range(m - 2):
        if not (z[i][2] and z[i + 1][2] and z[i + 2][2]):
            continue
        p0, p1, p2 = z[i][0], z[i + 1][0], z[i + 2][0]
        r = p2 - 2 * p1 + p0
        r[2] = wrap(r[2])
        s += r @ r
        for row, coef in ((i, 1.0), (i + 1, -2.0), (i + 2, 1.0)):
            add(row, w_s * 2 * r * coef)
    for i in range(1, m - 1):
        if not (z[i - 1][2] and z[i][2] and z[i + 1][2]):
            continue
        a = z[i][0][:2] - z[i - 1][0][:2]
        b = z[i + 1][0][:2] - z[i][0][:2]
        cross = a[0] * b[1] - a[1] * b[0]
        if turn == "none":
            continue
        if turn == "scaled":
            hit = _scaled_turn(a, b, dt)
            if hit is not None:
                r, dra, drb = hit
                c += r * r
                k = w_c * 2 * r
                add(i - 1, np.r_[-k * dra, 0.0])
                add(i, np.r_[k * (dra - drb), 0.0])
                add(i + 1, np.r_[k * drb, 0.0])
            continue
        if abs(cross) > C0 and np.hypot(*a) > L0 and np.hypot(*b) > L0:
            r = abs(cross) - C0
            c += r * r
            k = w_c * 2 * r * np.sign(cross)
            dca = np.array([b[1], -b[0]])
            dcb = np.array([-a[1], a[0]])
            add(i - 1, np.r_[-k * dca, 0.0])
            add(i, np.r_[k * (dca - dcb), 0.0])
            add(i + 1, np.r_[k * dcb, 0.0])
    for i in range(len(x0)):
        row = m - len(x0) + i
        r = z[row][0] - x0[i]
        r[2] = wrap(r[2])
        d += r @ r
        add(row, w_d * 2 * r)
    if turn == "none":
        w_c = 0.0
    return w_s * s + w_c * c + w_d * d, grad


def objective(*args, **kw):
    return objective_and_grad(*args, **kw)[0]


class FastObjective:
    """Vectorised numpy J and dJ/dx for one problem (same definitions, used to drive scipy).

    The anchored rows (existing history poses, then h_0) are stacked above the plan; `valid`
    marks rows that exist. Pinned plan rows are held at x0.
    """

    def __init__(
        self,
        x0,
        history=None,
        history_mask=None,
        w=(3.0, 8.0, 0.05),
        start="history",
        end="pinned",
        turn="paper",
        dt=0.5,
    ):
        self.x0 = np.asarray(x0, float)
        n = len(self.x0)
        if history is None:
            history = np.zeros((0, 3))
            history_mask = np.zeros(0, bool)
        history = np.asarray(history, float)
        hm = np.ones(len(history), bool) if history_mask is None else np.asarray(history_mask, bool)
        anchor = np.concatenate([np.where(hm[:, None], history, 0.0), np.zeros((1, 3))])
        anchor_valid = np.concatenate([hm, [True]])
        if start == "first_waypoint":
            anchor_valid[:] = False
        self.anchor, self.a = anchor, len(anchor)
        self.valid = np.concatenate([anchor_valid, np.ones(n, bool)])
        self.pinned = np.zeros(n, bool)
        self.pinned[n - 1] = end == "pinned"
        self.pinned[0] |= start == "first_waypoint"
        self.w = w
        self.turn, self.dt = turn, dt

    def __call__(self, v):
        w_s, w_c, w_d = self.w
        x = np.where(self.pinned[:, None], self.x0, v.reshape(self.x0.shape))
        z = np.concatenate([self.anchor, x])
        tri = self.valid[:-2] & self.valid[1:-1] & self.valid[2:]
        gz = np.zeros_like(z)
        r = z[2:] - 2 * z[1:-1] + z[:-2]
        r[:, 2] = wrap(r[:, 2])
        r[~tri] = 0.0
        s = np.sum(r**2)
        gz[2:] += 2 * w_s * r
        gz[1:-1] += -4 * w_s * r
        gz[:-2] += 2 * w_s * r
        a = z[1:-1, :2] - z[:-2, :2]
        b = z[2:, :2] - z[1:-1, :2]
        cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        la, lb = np.hypot(*a.T), np.hypot(*b.T)
        long = tri & (la > L0) & (lb > L0)
        if self.turn == "scaled":
            ok = tri & (la > 0) & (lb > 0)
            phi = np.arctan2(cross, np.sum(a * b, axis=1))
            gate = ok & (np.abs(phi) / self.dt > W0)
            h = np.where(gate, np.abs(phi) / self.dt - W0, 0.0)
            sa, sb = la**2, lb**2
            fa, fb = sa**2 / (sa**2 + L1**4), sb**2 / (sb**2 + L1**4)
            rc = fa * fb * h
            k = 2 * w_c * rc
            sa1, sb1 = np.where(ok, sa, 1.0), np.where(ok, sb, 1.0)
            dha = np.stack([a[:, 1], -a[:, 0]], 1) * (np.sign(phi) / self.dt / sa1)[:, None]
            dhb = np.stack([-b[:, 1], b[:, 0]], 1) * (np.sign(phi) / self.dt / sb1)[:, None]
            dfa = (4 * sa * L1**4 / (sa**2 + L1**4) ** 2)[:, None] * a
            dfb = (4 * sb * L1**4 / (sb**2 + L1**4) ** 2)[:, None] * b
            dca = k[:, None] * (fb[:, None] * (dfa * h[:, None] + fa[:, None] * dha))
            dcb = k[:, None] * (fa[:, None] * (dfb * h[:, None] + fb[:, None] * dhb))
        else:
            gate = long & (np.abs(cross) > C0) & (self.turn == "paper")
            rc = np.where(gate, np.abs(cross) - C0, 0.0)
            k = 2 * w_c * rc * np.sign(cross)
            dca = np.stack([b[:, 1], -b[:, 0]], 1) * k[:, None]
            dcb = np.stack([-a[:, 1], a[:, 0]], 1) * k[:, None]
        c = np.sum(rc**2)
        gz[:-2, :2] -= dca
        gz[1:-1, :2] += dca - dcb
        gz[2:, :2] += dcb
        rd = x - self.x0
        rd[:, 2] = wrap(rd[:, 2])
        d = np.sum(rd**2)
        g = gz[self.a :] + 2 * w_d * rd
        g[self.pinned] = 0.0
        return w_s * s + w_c * c + w_d * d, g.ravel()


def scipy_refine_fast(
    x0,
    history=None,
    history_mask=None,
    w=(3.0, 8.0, 0.05),
    start="history",
    end="pinned",
    turn="paper",
    dt=0.5,
    **options,
):
    """scipy L-BFGS-B (the paper's solver) with the vectorised reference. Returns (x, J, nit)."""
    f = FastObjective(x0, history, history_mask, w, start, end, turn, dt)
    res = scipy.optimize.minimize(f, f.x0.ravel(), jac=True, method="L-BFGS-B", options=options)
    x = np.where(f.pinned[:, None], f.x0, res.x.reshape(f.x0.shape))
    return x, f(x.ravel())[0], res.nit
