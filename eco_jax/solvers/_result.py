"""What every solver backend shares: the result type (failure is data) and the default tolerance."""

from typing import NamedTuple

import jax.numpy as jnp

from .._types import Array, Bool, Float, Int


class SolverResult(NamedTuple):
    """Outcome of one solve (vmap adds leading dims to every field).

    Attributes:
        x: (N, 3) solution plan poses (pinned rows exact).
        value: () final solver objective.
        grad_norm: () l2 norm of the objective's gradient at `x`.
        num_steps: () int, iterations taken.
        converged: () bool, the backend's stopping test was met before its iteration cap.
    """

    x: Float[Array, "N 3"]
    value: Float[Array, ""]
    grad_norm: Float[Array, ""]
    num_steps: Int[Array, ""]
    converged: Bool[Array, ""]


def default_tol(dtype) -> float:
    """Gradient-norm tolerance used when a config's ``tol`` is None: 1e-8 in float64, 1e-4 in
    float32 (float32 cannot resolve smaller gradients of this objective)."""
    return 1e-8 if jnp.finfo(dtype).bits == 64 else 1e-4
