"""ECO on PyTorch tensors, differentiable: a policy written in torch trains through ECO.

``refine(plans, history, mask, config=..., **shortcuts)`` is ``eco.refine`` on torch tensors
(optional extra ``torch``): the same options, checks and results (bit for bit), returned as
tensors on the plans' device. CPU tensors cross as numpy views (refine's host-side path); other
devices through DLPack, without a copy where jaxlib has the device, else through host memory.

Gradients. When any of plans, history or a weight given as a tensor requires grad (and grad
mode is on), the call is one ``torch.autograd.Function``: forward is ``eco.refine``; backward
is the VJP of refine's program at the same inputs, one compiled program per batch shape that
recomputes the solve (a second refine's cost, no Python retracing per call). The gradient of a
torch loss on the refined plan is so ECO's implicit gradient (the solver's optimality
condition, never its iterations: ``solvers``), the same as ``jax.grad`` of that loss written
in JAX. Differentiable outputs: ``plan``, ``poses``, ``objective``, ``initial_objective``;
``iterations``, ``converged`` and ``status`` are not. A plan that refine returns unchanged (a
reverted solve, the guard) passes its gradient straight through to the input.

Weights: ``weights=eco.Weights(w_s, w_c, w_d)`` whose leaves are floats or tensors (scalars or
of the batch's shape); tensor leaves that require grad receive their gradient.
"""

import functools

import jax
import numpy as np

try:
    import torch
except ImportError as e:  # pragma: no cover - exercised only without the extra
    raise ImportError(f"eco_jax.torch needs PyTorch: pip install -e '.[torch]' ({e})") from e

from . import cost
from .config import UNSET, RefineConfig, merged
from .refine import RefineResult, batch_program, precision, program_args
from .refine import refine as refine_jax

DIFFERENTIABLE = ("plan", "poses", "objective", "initial_objective")


def to_jax(tensor: "torch.Tensor") -> jax.Array:
    """A tensor as a JAX array (DLPack; the same memory where JAX has the tensor's device).

    The tensor is detached and made contiguous first; a GPU tensor whose device JAX lacks goes
    through host memory.
    """
    t = tensor.detach()
    if t.device.type != "cpu" and _jax_device(t.device) is None:
        t = t.cpu()
    return jax.dlpack.from_dlpack(t.contiguous())


def to_torch(array, device: "torch.device") -> "torch.Tensor":
    """A JAX or numpy array as a tensor on `device` (no copy where the memory can be shared)."""
    if isinstance(array, np.ndarray):
        a = array if array.flags.writeable else array.copy()  # torch warns on read-only memory
        return torch.from_numpy(np.ascontiguousarray(a)).to(device)
    return torch.from_dlpack(array).to(device)


def _jax_device(device: "torch.device"):
    """The JAX device matching a torch GPU device, or None (a CPU-only jaxlib)."""
    for d in jax.devices() if jax.default_backend() != "cpu" else ():
        if d.platform in ("gpu", "cuda", "rocm") and d.id == (device.index or 0):
            return d
    return None


def _array(x):
    """A tensor for ``eco.refine``: a numpy view on the CPU (refine's host-side fast path), else
    a JAX array on the tensor's device; other values (floats, None) unchanged."""
    if not isinstance(x, torch.Tensor):
        return x
    t = x.detach()
    return t.resolve_conj().resolve_neg().numpy() if t.device.type == "cpu" else to_jax(t)


def _checked_tensor(x, name: str):
    if x is None or isinstance(x, torch.Tensor):
        return x
    raise TypeError(f"{name} must be a torch.Tensor or None, got {type(x).__name__}")


def refine(
    plans: "torch.Tensor",
    history: "torch.Tensor | None" = None,
    history_mask: "torch.Tensor | None" = None,
    *,
    config: RefineConfig | None = None,
    weights: cost.Weights = UNSET,
    **shortcuts,
) -> RefineResult:
    """``eco.refine`` on torch tensors, differentiable by torch autograd.

    Args:
        plans: (..., N, 2) or (..., N, 3) tensor (any floating dtype, any device), ego frame.
        history: (..., K, 3) or (K, 3) tensor of executed poses (oldest first), or None.
        history_mask: (..., K) bool tensor, True where a history pose exists; None = all.
        config: the options as one ``RefineConfig`` (default: ``RefineConfig()``).
        weights: overrides ``config.weights``; each leaf a float or a tensor (scalar or of the
            batch shape), differentiable when it requires grad.
        **shortcuts: ``eco.refine``'s other keyword shortcuts (boundary, dt, solver, dtype, turn,
            guard, limits).

    Returns:
        ``RefineResult`` of tensors on the plans' device, in the dtype refine computes in
        (``config.dtype``; float64 by default), equal to ``eco.refine``'s bit for bit. The
        endpoint is the input's, bit for bit.

    Raises:
        TypeError: plans, history or history_mask is not a tensor (or None).
        ValueError: everything ``eco.refine`` rejects, named the same way.
    """
    plans = _checked_tensor(plans, "plans")
    if plans is None:
        raise TypeError("plans must be a torch.Tensor, got None")
    history = _checked_tensor(history, "history")
    history_mask = _checked_tensor(history_mask, "history_mask")
    config = merged(config, **shortcuts)
    weights = config.weights if weights is UNSET else weights
    if not isinstance(weights, cost.Weights):
        raise TypeError(f"weights must be an eco.Weights, got {type(weights).__name__}")
    tensors = [x for x in (plans, history, *weights) if isinstance(x, torch.Tensor)]
    call = _Call(config, history_mask, plans.device)
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return RefineResult(*_Refine.apply(call, plans, history, *weights))
    return RefineResult(*call.forward(plans, history, weights))


class _Call:
    """One call's options and the arrays its backward pass needs (autograd ignores it)."""

    def __init__(self, config: RefineConfig, history_mask, device) -> None:
        self.config, self.device = config, device
        self.mask = _array(history_mask)
        self.arrays = self.dtype = None

    def forward(self, plans, history, weights) -> list:
        """``eco.refine`` on the arrays; keeps them for ``pullback``."""
        p, h, w = _array(plans), _array(history), cost.Weights(*map(_array, weights))
        self.dtype, self.arrays = _dtype(self.config, plans), (p, h, w)
        with precision(self.dtype):
            res = refine_jax(p, h, self.mask, config=self.config, weights=w)
            return [to_torch(a, self.device) for a in res]

    def pullback(self, cotangents) -> tuple:
        """The VJP of (plan, poses, objective, initial_objective) at the forward's inputs, cast
        as refine casts them (``program_args``): only a backward pass pays for the casts."""
        statics = tuple(sorted(self.config.statics.items()))
        c = self.config
        with precision(self.dtype):
            p, h, m, w, dt, lim = program_args(
                *self.arrays[:2], self.mask, self.arrays[2], self.dtype, c.dt, c.limits
            )
            ct = tuple(_array(g) for g in cotangents)
            found = _pullback(p, h, m, w, dt, lim, ct, statics=statics)
            return tuple(jax.tree.map(np.asarray, found))


def _dtype(config: RefineConfig, plans: "torch.Tensor") -> str:
    """The dtype refine computes in: ``config.dtype``, or the plans' floating dtype."""
    if config.dtype is not None:
        return config.dtype
    return str(plans.dtype).removeprefix("torch.") if plans.dtype.is_floating_point else "float32"


@functools.partial(jax.jit, static_argnames="statics")
def _pullback(plans, history, mask, weights, dt, limits, cotangents, statics):
    """One compiled program per shape: refine's program linearised at the inputs (its solve
    recomputed, the same solution) and transposed: ECO's implicit gradient, never the
    iterations. Returns the cotangents of (plans, history, weights)."""
    program = functools.partial(batch_program, **dict(statics))

    def run(p, h, w):
        r = program(p, h, mask, w, dt, limits)
        return tuple(getattr(r, k) for k in DIFFERENTIABLE)

    return jax.vjp(run, plans, history, weights)[1](cotangents)


class _Refine(torch.autograd.Function):
    """refine as an autograd node: forward is ``eco.refine``, backward ``_pullback``."""

    @staticmethod
    def forward(ctx, call: _Call, plans, history, w_s, w_c, w_d):
        out = call.forward(plans, history, cost.Weights(w_s, w_c, w_d))
        ctx.call = call
        ctx.inputs = [
            (x.dtype, x.shape) if isinstance(x, torch.Tensor) else None
            for x in (plans, history, w_s, w_c, w_d)
        ]
        ctx.outputs = [(o.dtype, o.shape) for o in out[: len(DIFFERENTIABLE)]]
        ctx.set_materialize_grads(False)
        ctx.mark_non_differentiable(*out[len(DIFFERENTIABLE) :])
        return tuple(out)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, *grads):
        cotangents = [
            torch.zeros(shape, dtype=dtype) if g is None else g.to(dtype)
            for g, (dtype, shape) in zip(grads, ctx.outputs, strict=False)
        ]
        g_plans, g_history, g_weights = ctx.call.pullback(cotangents)
        found = (g_plans, g_history, *g_weights)
        return (None,) + tuple(  # None: the _Call argument
            None if meta is None else _grad(g, meta, ctx.call.device)
            for g, meta in zip(found, ctx.inputs, strict=True)
        )


def _grad(g, meta, device):
    """A cotangent as the gradient of an input of dtype and shape `meta`."""
    dtype, shape = meta
    t = to_torch(g, device).to(dtype)
    return t.reshape(shape) if t.shape != shape else t


__all__ = ["DIFFERENTIABLE", "RefineResult", "refine", "to_jax", "to_torch"]
