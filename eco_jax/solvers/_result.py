"""The result type every solver backend returns (failure is data, never an exception)."""

from typing import NamedTuple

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
