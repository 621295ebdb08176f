"""A refine compiled ahead of time for one batch shape: the single-plan path of a simulator loop.

``refine`` is general: every call checks its options, casts its inputs, hashes its static
configuration to find the compiled program, and transfers the result back. At B = 1 that
bookkeeping is a fixed cost per call. ``Refiner`` does it once:

    r = Refiner(n=6, k=2, batch=(1,))      # checks the options, compiles (about 1-3 s)
    out = r(plans, history, history_mask)  # a shape check, a finiteness check, one call

The result is ``refine``'s, bit for bit: the same jitted program (``refine._solve_batch``) is
lowered and compiled for the batch's bucket (``refine.BUCKETS``), dtype and options, and called
directly.
"""

import numpy as np

from . import cost
from ._types import check_real
from .boundary import Boundary, check_boundary
from .metrics.deficit import Limits, limits_preset
from .refine import (
    RefineResult,
    _first_bad,
    _flat,
    _padded,
    _solve_batch,
    _solver_config,
    _validate,
    bucket,
    check_guard,
    precision,
    solve_bucketed,
)
from .trajectory import DEFAULT_DT


class Refiner:
    """``refine`` for plans of one shape, compiled once (see the module note).

    Attributes:
        plan_shape: batch + (N, D), the shape every call's ``plans`` must have.
        history_shape: batch + (K, 3).
        dtype: "float64" or "float32", the compiled precision.
    """

    def __init__(
        self,
        n: int,
        k: int = 2,
        *,
        batch: tuple[int, ...] = (1,),
        d: int = 3,
        weights: cost.Weights = cost.Weights(),
        boundary: Boundary = Boundary(),
        dt: float = DEFAULT_DT,
        solver="lm",
        dtype: str = "float64",
        turn: str = "paper",
        guard: str | None = None,
        limits: str | Limits = "paper",
    ):
        """Check the options and compile.

        Args:
            n: waypoints per plan N (>= 3).
            k: history poses K (>= 0).
            batch: the batch shape of every call (``()`` for one unbatched plan).
            d: 3 for (x, y, theta) plans, 2 for positions.
            weights: default ECO weights (scalars); a call may pass its own.
            boundary, dt, solver, turn, guard, limits: as in ``refine``.
            dtype: "float64" or "float32".

        Raises:
            ValueError: as ``refine`` for a bad option or shape.
        """
        if dtype not in ("float64", "float32"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}")
        if d not in (2, 3):
            raise ValueError(f"d must be 2 or 3 (plan columns), got {d!r}")
        if isinstance(k, bool) or not isinstance(k, int) or k < 0:
            raise ValueError(f"k must be an integer >= 0, got {k!r}")
        self.batch = tuple(int(b) for b in batch)
        self.plan_shape = self.batch + (int(n), d)
        self.history_shape = self.batch + (k, 3)
        self.dtype = dtype
        self._np_dtype = np.dtype(dtype)
        self._boundary = check_boundary(Boundary(*boundary))
        self._config = _solver_config(solver)
        self._turn = cost.check_turn(turn)
        self._guard = check_guard(guard)
        probe = np.zeros(self.plan_shape, self._np_dtype)
        _validate(probe, np.zeros(self.history_shape), None, weights, dt)
        self._weights = self._cast_weights(weights)
        self._dt = np.asarray(dt, self._np_dtype)
        self._limits = Limits(*(np.asarray(v, self._np_dtype) for v in limits_preset(limits)))
        self._ones = np.ones(self.batch + (k,), bool)
        self._zeros = np.zeros(self.history_shape, self._np_dtype)
        flat = _flat(probe, self._zeros, self._ones, self._weights)
        chunk = _padded(flat, 0, bucket(len(flat.plans)))  # refine's program for this batch
        with precision(self.dtype):
            self._compiled = _solve_batch.lower(
                *chunk,
                self._dt,
                self._limits,
                boundary=self._boundary,
                config=self._config,
                turn=self._turn,
                guard=self._guard,
                count=np.asarray(0, np.int32),
            ).compile()

    def _cast_weights(self, weights) -> cost.Weights:
        w = cost.Weights(*(np.asarray(v, self._np_dtype) for v in weights))
        for name, v in zip(cost.Weights._fields, w, strict=True):
            if v.shape not in ((), self.batch):
                raise ValueError(
                    f"weights.{name} must be a scalar or of shape {self.batch}, got {v.shape}"
                )
        return cost.Weights(*(np.broadcast_to(v, self.batch) for v in w))  # one compiled shape

    def _array(self, a, name: str, shape: tuple, mask: bool = False) -> np.ndarray:
        a = check_real(a, name, mask=mask)
        a = np.asarray(a, bool if mask else self._np_dtype)
        if a.shape != shape:
            raise ValueError(f"{name} must have shape {shape} (this Refiner's), got {a.shape}")
        return a

    def __call__(self, plans, history=None, history_mask=None, *, weights=None) -> RefineResult:
        """Refine `plans` (shape ``plan_shape``) as ``refine`` would; numpy arrays out.

        Args:
            plans: batch + (N, D) plans, ego frame.
            history: batch + (K, 3) executed poses, or None (zeros, all masked out when K > 0).
            history_mask: batch + (K,) bool, or None (all True when `history` is given).
            weights: per-call ECO weights (scalars or of the batch shape), or None for the
                constructor's.

        Raises:
            ValueError: a wrong shape (naming the argument and both shapes), a non-real array,
                or a non-finite value (naming the first batch index).
        """
        p = self._array(plans, "plans", self.plan_shape)
        if history is None:
            if history_mask is not None:
                raise ValueError("history_mask given without history")
            h, m = self._zeros, np.zeros_like(self._ones)  # no executed past: rows masked out
        else:
            h = self._array(history, "history", self.history_shape)
            m = self._ones
            if history_mask is not None:
                m = self._array(history_mask, "history_mask", self._ones.shape, mask=True)
        idx = _first_bad(p, self.batch)
        if idx is not None:
            raise ValueError(f"plans has non-finite values at batch index {idx} (shape {p.shape})")
        idx = _first_bad(h, self.batch, m)
        if idx is not None:
            raise ValueError(
                f"history has non-finite values at batch index {idx} where history_mask is True "
                f"(shape {h.shape})"
            )
        w = self._weights
        if weights is not None:
            _validate(p, None, None, weights, 1.0)
            w = self._cast_weights(weights)
        with precision(self.dtype):
            out = solve_bucketed(
                _flat(p, h, m, w),
                lambda chunk, count: self._compiled(*chunk, self._dt, self._limits, count=count),
            )
        return RefineResult(*(a.reshape(self.batch + a.shape[1:]) for a in out))
