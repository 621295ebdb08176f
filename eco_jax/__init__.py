"""eco_jax: batched, differentiable Endpoint-Constrained Optimization of driving trajectories."""

from . import boundary as boundary
from . import cost as cost
from . import frames as frames
from . import trajectory as trajectory
from .boundary import Boundary as Boundary
from .boundary import Problem as Problem
from .cost import Weights as Weights
from .cost import deviation as deviation
from .cost import objective as objective
from .cost import smoothness as smoothness
from .cost import turn_penalty as turn_penalty
from .data.logs import history_from_log as history_from_log
from .data.logs import windows_from_log as windows_from_log
from .refine import DEFAULT_DT as DEFAULT_DT
from .refine import RefineResult as RefineResult
from .refine import refine as refine
from .solvers import LbfgsConfig as LbfgsConfig
from .trajectory import headings_from_positions as headings_from_positions
from .trajectory import wrap as wrap

__all__ = [
    "DEFAULT_DT",
    "Boundary",
    "LbfgsConfig",
    "Problem",
    "RefineResult",
    "Weights",
    "boundary",
    "cost",
    "deviation",
    "frames",
    "headings_from_positions",
    "history_from_log",
    "objective",
    "refine",
    "smoothness",
    "trajectory",
    "turn_penalty",
    "windows_from_log",
    "wrap",
]
