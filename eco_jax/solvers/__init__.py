"""Solver backends for ECO. Each exposes ``solve(x0, problem, weights, config) -> SolverResult``.

Only ``solvers/lbfgs.py`` imports jaxopt, so the L-BFGS backend can be swapped without touching
the rest of the package.
"""

from ._result import SolverResult as SolverResult
from .lbfgs import LbfgsConfig as LbfgsConfig

__all__ = ["LbfgsConfig", "SolverResult"]
