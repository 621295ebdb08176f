"""L-BFGS backend (jaxopt), the paper's solver family; the only module that imports jaxopt.

Minimises ``cost.solver_objective(x, problem, weights)`` over the (N, 3) plan poses from ``x0``.
jaxopt stops when the l2 norm of the gradient falls below ``tol``. `problem` and `weights` are
passed to ``run`` as arguments (never closed over), so implicit differentiation gives gradients
with respect to both.
"""

import dataclasses
import functools
import warnings

from .. import cost
from .._types import Array, Float
from ..boundary import Problem, apply_pins
from ._result import SolverResult, default_tol

with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message="JAXopt is no longer maintained")
    import jaxopt


@dataclasses.dataclass(frozen=True)
class LbfgsConfig:
    """Static L-BFGS settings (changing one recompiles).

    Attributes:
        maxiter: iteration cap.
        tol: stopping tolerance on the l2 gradient norm; None picks 1e-8 in float64 and 1e-4
            in float32 (float32 cannot resolve smaller gradients of this objective).
        history: number of stored (s, y) pairs.
        linesearch: jaxopt line search ("zoom", "backtracking", "hager-zhang").
        maxls: line-search iteration cap.
        implicit_diff: differentiate the solution by the implicit function theorem.
    """

    maxiter: int = 200
    tol: float | None = None
    history: int = 10
    linesearch: str = "zoom"
    maxls: int = 30
    implicit_diff: bool = True


def solve(
    x0: Float[Array, "N 3"],
    problem: Problem,
    weights: cost.Weights,
    config: LbfgsConfig,
    *,
    turn: str = "paper",
) -> SolverResult:
    """Run jaxopt L-BFGS on one plan.

    Args:
        x0: (N, 3) initial plan poses (the policy's plan).
        problem: the ECO problem.
        weights: ECO weights.
        config: static settings.
        turn: the turn-penalty variant of the objective (``cost.TURNS``, static).

    Returns:
        SolverResult with pins applied to `x`.
    """
    tol = default_tol(x0.dtype) if config.tol is None else config.tol
    solver = jaxopt.LBFGS(
        fun=functools.partial(cost.solver_objective, turn=turn),
        maxiter=config.maxiter,
        tol=tol,
        history_size=config.history,
        linesearch=config.linesearch,
        maxls=config.maxls,
        implicit_diff=config.implicit_diff,
        implicit_diff_solve=jaxopt.linear_solve.solve_lu,
    )
    x, state = solver.run(x0, problem, weights)
    x = apply_pins(x, problem)
    return SolverResult(
        x=x,
        value=state.value,
        grad_norm=state.error,
        num_steps=state.iter_num,
        converged=state.error <= tol,
    )
