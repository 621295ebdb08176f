"""eco_jax.torch: eco.refine on torch tensors, and its gradients through torch autograd.

References: ``eco.refine`` on the same plans as numpy (the results, bit for bit), torch's own
``gradcheck`` (central finite differences of the solved plan, float64, tight solver tolerance
so that solve noise stays far below the step), ``jax.grad`` of the same scalar written in JAX,
and exact identities (the pinned endpoint passes its gradient straight through; a history
shared by the batch gets the sum of the per-plan gradients). Plans are emulated from real-log
windows (nuScenes), chosen with no turn-penalty gate at the threshold: a gate switching under a
finite-difference step makes x* only piecewise smooth (tests/test_implicit_diff.py).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import eco_jax as eco

from . import helpers

torch = pytest.importorskip("torch")
from eco_jax import torch as eco_torch  # noqa: E402

pytestmark = pytest.mark.usefixtures("x64")
TIGHT = eco.GaussNewtonConfig(tol=1e-10, maxiter=500)  # finite differences need a tight solve


@pytest.fixture(scope="module")
def logs():
    """5 real-log windows (float64): emulated plans, executed history, mask, recorded future."""
    plans, hist, mask, future = helpers.real_plans(limit=5, seed=3)
    return plans.astype(np.float64), hist, mask, future


def _tensors(plans, hist, mask, grad=True):
    p = torch.tensor(plans, dtype=torch.float64, requires_grad=grad)
    return p, torch.tensor(hist, dtype=torch.float64), torch.tensor(mask)


def test_no_grad_results_equal_eco_refine(logs):
    plans, hist, mask, _ = logs
    want = eco.refine(plans, hist, mask)
    with torch.no_grad():
        got = eco_torch.refine(*_tensors(plans, hist, mask))
    for name, a, b in zip(want._fields, got, want, strict=True):
        assert isinstance(a, torch.Tensor), name
        np.testing.assert_array_equal(a.numpy(), b, err_msg=name)
    assert torch.equal(got.plan[:, -1], torch.tensor(plans[:, -1]))  # the endpoint, bit for bit
    assert not (got.plan[:, 1:-1] == torch.tensor(plans[:, 1:-1])).all()  # and it did refine


def test_grad_path_results_equal_eco_refine(logs):
    """The differentiable path's forward pass is refine itself: the same results bit for bit."""
    plans, hist, mask, _ = logs
    want = eco.refine(plans, hist, mask)
    got = eco_torch.refine(*_tensors(plans, hist, mask))
    assert got.poses.requires_grad and got.objective.requires_grad
    assert not got.status.requires_grad and not got.converged.requires_grad
    for name, a, b in zip(want._fields, got, want, strict=True):
        np.testing.assert_array_equal(a.detach().numpy(), b, err_msg=name)


def test_float32_positions_and_dtype_options(logs):
    plans, hist, mask, _ = logs
    p32 = torch.tensor(plans[..., :2], dtype=torch.float32)
    got = eco_torch.refine(p32, torch.tensor(hist), torch.tensor(mask), dtype=None)
    want = eco.refine(plans[..., :2].astype(np.float32), hist, mask, dtype=None)
    assert got.plan.dtype == torch.float32 and got.plan.shape == p32.shape
    np.testing.assert_array_equal(got.plan.numpy(), want.plan)
    assert torch.equal(got.plan[:, -1], p32[:, -1])


def test_gradcheck_plans_history_weights(logs):
    """torch.autograd.gradcheck (central differences, float64) of the refined plan and its
    objective with respect to the plans, the history and the three weights."""
    plans, hist, mask, _ = logs
    p = torch.tensor(plans[:3], dtype=torch.float64, requires_grad=True)
    h = torch.tensor(hist[:3], dtype=torch.float64, requires_grad=True)
    m = torch.tensor(mask[:3])
    w = [torch.tensor(v, dtype=torch.float64, requires_grad=True) for v in (3.0, 8.0, 0.05)]

    def f(p, h, ws, wc, wd):
        r = eco_torch.refine(p, h, m, weights=eco.Weights(ws, wc, wd), solver=TIGHT)
        assert r.converged.all()  # a stalled solve would measure its stopping point
        return r.plan, r.objective

    assert torch.autograd.gradcheck(f, (p, h, *w), eps=1e-5, atol=1e-6, rtol=1e-4)


def test_gradient_equals_jax_grad(logs):
    """The gradient of a loss on the refined plan, torch against jax.grad of the same loss."""
    plans, hist, mask, future = logs
    p, h, m = _tensors(plans, hist, mask)
    w_d = torch.tensor(0.05, dtype=torch.float64, requires_grad=True)
    r = eco_torch.refine(p, h, m, weights=eco.Weights(3.0, 8.0, w_d))
    loss = ((r.plan[..., :2] - torch.tensor(future[..., :2])) ** 2).sum() + r.objective.sum()
    loss.backward()

    def jax_loss(x, wd):
        rr = eco.refine(x, jnp.asarray(hist), jnp.asarray(mask), weights=eco.Weights(3.0, 8.0, wd))
        return jnp.sum((rr.plan[..., :2] - future[..., :2]) ** 2) + jnp.sum(rr.objective)

    gx, gw = jax.grad(jax_loss, argnums=(0, 1))(jnp.asarray(plans), jnp.asarray(0.05))
    np.testing.assert_allclose(p.grad.numpy(), gx, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(w_d.grad.numpy(), gw, rtol=1e-10)
    assert np.abs(p.grad.numpy()).max() > 1e-3  # a gradient that is there


def test_endpoint_gradient_passes_through_and_shared_history_sums(logs):
    plans, hist, mask, _ = logs
    p = torch.tensor(plans, dtype=torch.float64, requires_grad=True)
    shared = torch.tensor(hist[0], dtype=torch.float64, requires_grad=True)  # (K, 3) for all
    r = eco_torch.refine(p, shared)
    r.plan[:, -1].sum().backward(retain_graph=True)  # d(endpoint)/d(plans): the identity
    expect = torch.zeros_like(p)
    expect[:, -1] = 1.0
    assert torch.equal(p.grad, expect)
    assert torch.equal(shared.grad, torch.zeros_like(shared))  # the endpoint ignores history
    p.grad = shared.grad = None
    g = torch.randn_like(r.plan)
    (r.plan * g).sum().backward()
    one_by_one = sum(
        torch.autograd.grad(
            (eco_torch.refine(p[i : i + 1], shared).plan * g[i : i + 1]).sum(), shared
        )[0]
        for i in range(len(plans))
    )
    torch.testing.assert_close(shared.grad, one_by_one, rtol=1e-9, atol=1e-12)


def test_inputs_checked_like_refine(logs):
    plans, hist, mask, _ = logs
    p, h, m = _tensors(plans, hist, mask)
    with pytest.raises(TypeError, match="plans must be a torch.Tensor"):
        eco_torch.refine(plans, h, m)
    with pytest.raises(TypeError, match="history must be a torch.Tensor"):
        eco_torch.refine(p, hist, m)
    bad = p.detach().clone()
    bad[2, 3, 0] = float("nan")
    for grad in (False, True):
        with pytest.raises(ValueError, match=r"plans has non-finite values at batch index \(2,\)"):
            eco_torch.refine(bad.requires_grad_(grad), h, m)
    with pytest.raises(ValueError, match="history_mask must have shape"):
        eco_torch.refine(p, h, m[:, :1])


def test_eco_refine_takes_foreign_arrays(logs):
    """eco.refine reads a torch tensor through __array__ (numpy out), an object with only
    __dlpack__ through DLPack, and names a tensor it cannot read and what to use instead."""
    plans, hist, mask, _ = logs
    want = eco.refine(plans, hist, mask)
    got = eco.refine(torch.tensor(plans), torch.tensor(hist), torch.tensor(mask))
    assert isinstance(got.plan, np.ndarray)
    np.testing.assert_array_equal(got.plan, want.plan)

    class DlpackOnly:  # what a GPU array library looks like to numpy: no __array__
        dtype = torch.float64

        def __init__(self, t):
            self.t = t

        def __dlpack__(self, **kw):
            return self.t.__dlpack__(**kw)

        def __dlpack_device__(self):
            return self.t.__dlpack_device__()

    got = eco.refine(DlpackOnly(torch.tensor(plans)), hist, mask)
    np.testing.assert_array_equal(got.plan, want.plan)
    with pytest.raises(ValueError, match=r"plans is a torch.Tensor .*eco_jax.torch.refine"):
        eco.refine(torch.tensor(plans, requires_grad=True), hist, mask)
    with pytest.raises(ValueError, match="history must be a real numeric array, got dtype complex"):
        eco.refine(plans, torch.tensor(hist, dtype=torch.complex128), mask)
