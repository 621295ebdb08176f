"""How far ``refine`` is from the machine's arithmetic limit (issue 18's roofline line).

Two numbers measured in the same process as the throughput rows:

- the machine's float64 (or float32) peak as jax reaches it: a batched square matmul
  (64 x 256 x 256 @ 256 x 256, the most compute-dense program XLA:CPU runs), best of several
  calls, 2 m^3 flops per product;
- the arithmetic the algorithm needs, counted by hand from what one iteration of the batched
  solver computes (``algorithm_flops``: the positions' LM step on banded matrices, the heading
  solve apart), times the iterations the solve reported; achieved GFLOP/s = flops per plan x
  plans per second.

For scale the line also gives XLA's own count for one iteration of the dense per-plan reference
solver (``solvers.gauss_newton.update``, ``cost_analysis()['flops']``): it builds the turn
Jacobian from shifted identity matrices and factors the 3N x 3N dense matrix, so it counts
about 30x the arithmetic the algorithm needs; a rate computed from it would flatter the solver.
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

from eco_jax import cost
from eco_jax.boundary import Boundary, make_problem
from eco_jax.solvers import gauss_newton


def peak_gflops(dtype: str = "float64", repeats: int = 7) -> float:
    """Best-of-`repeats` GFLOP/s of a batched (64, 256, 256) matmul in `dtype`."""
    key = jax.random.key(0)
    a = jax.random.normal(key, (64, 256, 256), dtype)
    b = jax.random.normal(jax.random.fold_in(key, 1), (256, 256), dtype)
    f = jax.jit(jnp.matmul)
    f(a, b).block_until_ready()
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        f(a, b).block_until_ready()
        best = min(best, time.perf_counter() - t0)
    return 2.0 * 64 * 256**3 / best / 1e9


def flops_per_iteration(plan, hist, mask, dtype: str = "float64", turn: str = "paper") -> float:
    """XLA's flop count of one dense LM iteration (``gauss_newton.update``) on one plan."""
    x0 = jnp.asarray(plan, dtype)
    problem = make_problem(
        x0, jnp.asarray(hist, dtype), jnp.asarray(mask), Boundary(), dt=jnp.asarray(0.5, dtype)
    )
    w = cost.Weights(*(jnp.asarray(v, dtype) for v in cost.Weights()))
    config = gauss_newton.GaussNewtonConfig()
    state = gauss_newton.init(x0, problem, w, config, turn=turn)
    step = jax.jit(gauss_newton.update, static_argnames=("config", "turn"))
    compiled = step.lower(x0, state, problem, w, config=config, turn=turn).compile()
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list | tuple):  # older jax: one dict per computation
        analysis = analysis[0]
    return float(analysis.get("flops", np.nan))


def algorithm_flops(n: int, k: int = 2, heading_steps: int = 3) -> tuple[float, float]:
    """Flops of one positions LM iteration and of the heading solve, for one plan (by hand).

    With V = 2 (N - 1) position variables (the endpoint pinned), M = K + 1 + N rows of z and
    T = M - 2 triples, one iteration evaluates the residuals twice (at x and at the trial
    point: smoothness 2T rows of 4 flops, turn penalty T triples of 16: chords, cross product,
    squared lengths, hinge, weight; deviation 2N of 2; the sum of squares), forms g = 2 J^T r
    (nonzeros: 3 per smoothness row, 6 per turn row, 1 per deviation row; 2 flops each), the
    Gauss-Newton matrix (the constant banded part plus 2 J_c^T J_c: 6 x 6 per triple, 2 flops
    per entry), factors it as a band of half-width w = 5 (V (w^2 + 3 w)), solves twice
    (2 x 2 V w) and computes the predicted reduction (2 V w + 4 V). The headings' exact Newton
    solve (N - 1 unknowns, a pentadiagonal system) costs about 60 (N - 1) flops a step.

    Returns:
        (flops per LM iteration, flops of the heading solve).
    """
    v, m = 2 * (n - 1), k + 1 + n
    t, w = m - 2, 5
    residuals = 2 * t * 4 + t * 16 + 2 * n * 2 + 2 * (3 * t + 2 * n)
    gradient = 2 * (3 * 2 * t + 6 * t + 2 * n)
    matrix = 72 * t + v * (2 * w + 1)
    factor = v * (w * w + 3 * w)
    solves = 2 * 2 * v * w
    predicted = 2 * v * w + 4 * v
    per_iteration = 2 * residuals + gradient + matrix + factor + solves + predicted
    return float(per_iteration), float(60 * (n - 1) * heading_steps)


def roofline_line(
    us_per_plan: float, iterations, n: int, peak: float, dense_iteration: float
) -> str:
    """One printable line: flops per plan (mean iterations), achieved rate vs peak."""
    it = np.asarray(iterations, float)
    per_iter, headings = algorithm_flops(n)
    per_plan = per_iter * it.mean() + headings
    achieved = per_plan / (us_per_plan * 1e-6) / 1e9
    return (
        f"# roofline: {per_iter:.0f} flop per LM iteration + {headings:.0f} for the headings "
        f"(by hand, bench/_roofline.py); {per_plan:.0f} flop per plan at the mean "
        f"{it.mean():.1f} iterations (median {np.median(it):.0f}); at {us_per_plan:.1f} us/plan "
        f"that is {achieved:.2f} GFLOP/s against a measured matmul peak of {peak:.1f} GFLOP/s "
        f"({100 * achieved / peak:.1f} % of peak; XLA counts {dense_iteration:.0f} flop for one "
        f"iteration of the dense per-plan solver)"
    )
