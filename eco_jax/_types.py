"""Array type aliases shared by eco_jax modules (jaxtyping dims, listed below), and the one
test of what a real numeric array is (``check_real``, used by refine, the metrics and the reader).

Dims: ``N`` plan waypoints, ``K`` history poses (oldest first), ``M = K + 1 + N`` rows of the
extended trajectory ``z`` (history, current pose, plan), ``B`` batch, ``G`` sweep grid.
"""

import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.typing import ArrayLike
from jaxtyping import Bool, Float, Int

Scalar = Float[Array, ""]
ScalarLike = float | ArrayLike
Poses = Float[Array, "*batch n 3"]
Positions = Float[Array, "*batch n 2"]
Plan = Float[Array, "N 3"]
Traj = Float[Array, "M 3"]
Mask = Bool[Array, "M"]

REAL_KINDS = "iuf"  # numpy dtype kinds of a real numeric array: int, unsigned int, float


def foreign_array(x, name: str):
    """An array of another library (a torch tensor, say) as numpy through ``__array__``, or, where
    that fails (a GPU tensor), as a JAX array through ``__dlpack__``.

    Raises:
        ValueError: neither works, naming the argument, its type and how to convert it (a torch
            tensor that requires grad: ``eco_jax.torch.refine`` differentiates through ECO).
    """
    kind = f"{type(x).__module__}.{type(x).__qualname__}"
    errors = []
    for attr, convert in (("__array__", np.asarray), ("__dlpack__", _from_dlpack)):
        if hasattr(x, attr):
            try:
                return convert(x)
            except (RuntimeError, TypeError, ValueError, BufferError) as e:
                errors.append(f"{attr}: {e}")
    why = "; ".join(errors) or "it has neither __array__ nor __dlpack__"
    hint = "pass a numpy or JAX array"
    if kind.startswith("torch."):
        hint = (
            "use eco_jax.torch.refine for torch tensors (gradients included), "
            "or pass t.detach().cpu().numpy()"
        )
    raise ValueError(f"{name} is a {kind} that could not be read as an array ({why}): {hint}")


def _from_dlpack(x):
    import jax.dlpack  # noqa: PLC0415 - only for foreign arrays

    return jax.dlpack.from_dlpack(x)


def check_real(x, name: str, *, mask: bool = False):
    """Return `x` if it is a real numeric array; else raise ValueError naming the argument.

    Arrays of another library (torch, cupy: a dtype numpy does not know) are first read
    through ``foreign_array``. Arrays (numpy, JAX, tracers) are checked by dtype only, which is
    static, so the check is free under ``jax.jit`` and costs well under a microsecond on
    concrete arrays; Python ints and floats pass; anything else (nested lists, None, strings)
    goes through ``np.asarray`` first, and `x` comes back as that numpy array.

    Args:
        x: the value to check.
        name: how the error names it (``"plans"``, ``"column 'plan':"``).
        mask: also accept bool (a mask, cast to bool by its user).

    Returns:
        `x` unchanged, or as a numpy array when it was a Python sequence or a foreign array
        (a JAX array when only ``__dlpack__`` could read it).

    Raises:
        ValueError: `x` is ragged, or its dtype is object, string, complex or (unless `mask`)
            bool.
    """
    dtype = getattr(x, "dtype", None)
    if dtype is not None and not isinstance(dtype, np.dtype) and not hasattr(dtype, "kind"):
        x = foreign_array(x, name)  # torch, cupy, ...: a dtype numpy does not know
        dtype = x.dtype
    if dtype is None:
        if isinstance(x, int | float) and (mask or not isinstance(x, bool)):
            return x
        try:
            x = np.asarray(x)
        except ValueError as e:  # ragged nested sequences
            msg = f"{name} must be a real numeric array, got a ragged sequence ({e})"
            raise ValueError(msg) from None
        except TypeError:  # e.g. a list of tracers: jnp.asarray stacks it where it is used
            return x
        dtype = x.dtype
    kind = getattr(dtype, "kind", "O")
    if kind in REAL_KINDS or (mask and kind == "b"):
        return x
    if kind == "V" and jnp.issubdtype(dtype, jnp.floating):  # bfloat16, float8 (ml_dtypes)
        return x
    what = "a real numeric or bool array" if mask else "a real numeric array"
    why = " (an object array, e.g. holding None or strings)" if kind == "O" else ""
    raise ValueError(f"{name} must be {what}, got dtype {dtype}{why}")


__all__ = [
    "REAL_KINDS",
    "Array",
    "ArrayLike",
    "Bool",
    "Float",
    "Int",
    "Scalar",
    "ScalarLike",
    "check_real",
    "foreign_array",
]
