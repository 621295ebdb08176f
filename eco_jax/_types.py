"""Array type aliases shared by eco_jax modules (jaxtyping dims, see DESIGN.md).

Dims: ``N`` plan waypoints, ``K`` history poses (oldest first), ``M = K + 1 + N`` rows of the
extended trajectory ``z`` (history, current pose, plan), ``B`` batch, ``G`` sweep grid.
"""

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

__all__ = ["Array", "ArrayLike", "Bool", "Float", "Int", "Scalar", "ScalarLike"]
