"""Time per plan of a compiled call, warm: what a study reports beside each method's scores.

A method's first call compiles (``bench/compile_time.py`` and ``bench/cold_start.py`` measure that
cost); the column the studies print is the second call's wall time over the plans it processed,
so that ECO and its peers are compared at the same footing. One repeat: the studies' tables are
not benchmarks (``bench/qp_smoother.py`` repeats and names the CPU).
"""

import time
from collections.abc import Callable

import jax


def warm_ms_per_plan(fn: Callable, *args, plans: int, **kwargs):
    """Run ``fn(*args, **kwargs)`` twice; return (its result, the second run's ms per plan).

    Args:
        fn: a jax-traceable call (compiled or not) returning arrays.
        *args, **kwargs: its arguments.
        plans: the number of plans the call processes (> 0).

    Returns:
        (result, milliseconds per plan of the second, warm, call).
    """
    if plans < 1:
        raise ValueError(f"plans must be >= 1, got {plans}")
    out = jax.block_until_ready(fn(*args, **kwargs))
    start = time.perf_counter()
    jax.block_until_ready(fn(*args, **kwargs))
    return out, 1e3 * (time.perf_counter() - start) / plans
