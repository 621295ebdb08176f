"""``RefineConfig``: every option of a refine as one value, checked once at construction.

    config = eco.RefineConfig(turn="scaled", guard="deficit")
    res = eco.refine(plans, history, mask, config=config)
    r = eco.Refiner(6, 2, batch=(1,), config=config)

The adapters, the proxy, the stream, the studies, the closed loop and tune take the same value.
Which fields are compiled in and which are data: ``boundary``, ``solver``, ``turn``,
``deviation``, ``guard`` and ``dtype`` are static (a change recompiles); ``weights``, ``dt`` and
``limits`` are arrays.
"""

import dataclasses

from . import _checks, cost
from .boundary import Boundary, check_boundary
from .metrics.deficit import Limits, limits_preset
from .solvers import SolverConfig, solver_config
from .trajectory import DEFAULT_DT


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """The options of ``refine`` (see there for their meaning).

    Attributes:
        weights: ECO weights (``cost.Weights``); each a scalar, or an array of the batch shape
            (checked against the plans at the call).
        boundary: ``Boundary(start, end)``.
        solver: a ``GaussNewtonConfig`` or ``LbfgsConfig``; "lm" or "lbfgs" are shortcuts for
            their defaults.
        dtype: "float64" (default), "float32", or None for the input's floating dtype.
        turn: the turn-penalty variant, "paper" (default), "scaled" or "none".
        deviation: how w_d is set, "fixed" (default: as given) or "adaptive" (per plan, from
            its own roughness; ``cost``'s module docstring).
        guard: None (default) or "deficit" (revert plans whose kinematic deficit rose).
        limits: the guard's motion limits, a ``Limits`` or a preset name ("paper", "hugsim",
            "navsim").
        dt: the waypoint period in seconds.

    Raises:
        ValueError: an option out of its choices, naming the field.
    """

    weights: cost.Weights = cost.Weights()
    boundary: Boundary = Boundary()
    solver: SolverConfig = dataclasses.field(default_factory=lambda: solver_config("lm"))
    dtype: str | None = "float64"
    turn: str = "paper"
    deviation: str = "fixed"
    guard: str | None = None
    limits: Limits = dataclasses.field(default_factory=lambda: limits_preset("paper"))
    dt: float = DEFAULT_DT

    def __post_init__(self):
        weights = cost.Weights(*self.weights)
        _checks.check_weights(weights)
        _checks.check_dt(self.dt)
        checked = {
            "weights": weights,
            "boundary": check_boundary(Boundary(*self.boundary)),
            "solver": solver_config(self.solver),
            "dtype": _checks.check_dtype(self.dtype),
            "turn": cost.check_turn(self.turn),
            "deviation": cost.check_deviation(self.deviation),
            "guard": _checks.check_guard(self.guard),
            "limits": limits_preset(self.limits),
        }
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    def replace(self, **changes) -> "RefineConfig":
        """A copy with `changes` applied (and checked)."""
        return dataclasses.replace(self, **changes)

    @property
    def statics(self) -> dict:
        """The compiled-in options, as ``refine``'s program takes them."""
        return {
            "boundary": self.boundary,
            "config": self.solver,
            "turn": self.turn,
            "deviation": self.deviation,
            "guard": self.guard,
        }


DEFAULT = RefineConfig()

# Named ECO configurations that every study shows side by side (``docs/peers.md`` has the
# measurements behind each). "paper" is the published objective and stays the default.
PRESETS = {
    "paper": DEFAULT,
    "scaled": DEFAULT.replace(turn="scaled"),
    # the configuration that beats Autoware's QP smoother (docs/peers.md)
    "adaptive": DEFAULT.replace(turn="scaled", deviation="adaptive", guard="deficit"),
}

UNSET = object()  # a keyword shortcut the caller did not pass


def merged(config: RefineConfig | None, **options) -> RefineConfig:
    """`config` (or the default) with the keyword shortcuts that were passed (not ``UNSET``)."""
    base = DEFAULT if config is None else config
    if not isinstance(base, RefineConfig):
        raise TypeError(f"config must be a RefineConfig, got {type(base).__name__}")
    changes = {k: v for k, v in options.items() if v is not UNSET}
    return base.replace(**changes) if changes else base
