"""``Refiner``: refine compiled once for a shape gives ``refine``'s result bit for bit."""

import numpy as np
import pytest

import eco_jax as eco
from eco_jax.refiner import Refiner

from . import helpers


@pytest.fixture(scope="module")
def plans():
    """Six real-log windows (shared nuScenes logs) with emulated noisy plans."""
    p, h, m, _ = helpers.real_plans(limit=6)
    return p, h, m


@pytest.mark.parametrize(
    "options",
    [
        dict(),
        dict(d=2, guard="deficit"),
        dict(turn="scaled", dtype="float32"),
    ],
    ids=["poses", "positions-guard", "scaled-float32"],
)
def test_refiner_equals_refine(plans, options):
    p, h, m = plans
    d = options.pop("d", 3)
    r = Refiner(6, h.shape[-2], batch=(1,), d=d, **options)
    for i in range(len(p)):
        args = (p[i : i + 1, :, :d], h[i : i + 1], m[i : i + 1])
        want = eco.refine(*args, **options)
        got = r(*args)
        for name, a, b in zip(eco.RefineResult._fields, want, got, strict=True):
            np.testing.assert_array_equal(a, b, err_msg=f"{name}, plan {i}")
    assert got.plan.dtype == np.dtype(options.get("dtype", "float64"))


def test_refiner_batched_and_per_call_weights(plans):
    p, h, m = plans
    w = eco.Weights(w_s=np.linspace(1.0, 4.0, len(p)), w_c=8.0, w_d=0.05)
    r = Refiner(6, h.shape[-2], batch=(len(p),))
    want = eco.refine(p, h, m, weights=w)
    got = r(p, h, m, weights=w)
    np.testing.assert_array_equal(want.poses, got.poses)
    assert not np.array_equal(got.poses, r(p, h, m).poses)  # the weights reached the solve


def test_refiner_without_history_masks_every_row(plans):
    p, h, m = plans
    r = Refiner(6, h.shape[-2], batch=(1,))
    got = r(p[:1])
    want = r(p[:1], h[:1], np.zeros_like(m[:1]))
    np.testing.assert_array_equal(got.poses, want.poses)


def test_refiner_errors_name_the_field(plans):
    p, h, m = plans
    r = Refiner(6, h.shape[-2], batch=(1,))
    with pytest.raises(ValueError, match=r"plans must have shape \(1, 6, 3\).*\(1, 7, 3\)"):
        r(np.zeros((1, 7, 3)))
    with pytest.raises(ValueError, match="history must have shape"):
        r(p[:1], h[:1, :1])
    with pytest.raises(ValueError, match="history_mask must have shape"):
        r(p[:1], h[:1], m[:1, :1])
    bad = p[:1].copy()
    bad[0, 2, 1] = np.nan
    with pytest.raises(ValueError, match=r"plans has non-finite values at batch index \(0,\)"):
        r(bad, h[:1], m[:1])
    with pytest.raises(ValueError, match="plans"):
        r(np.array([[None] * 3] * 6, object)[None])
    with pytest.raises(ValueError, match="weights.w_s"):
        r(p[:1], h[:1], m[:1], weights=eco.Weights(w_s=-1.0))
    with pytest.raises(ValueError, match="dtype"):
        Refiner(6, dtype="float16")
    with pytest.raises(ValueError, match="guard"):
        Refiner(6, guard="always")
