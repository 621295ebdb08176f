import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import eco_jax as eco
from eco_jax import boundary


@pytest.mark.parametrize("start,end", list(itertools.product(boundary.STARTS, boundary.ENDS)))
def test_masks(start, end):
    h = np.array([[-2.0, 0, 0], [-1.0, 0, 0]])
    p = boundary.make_problem(
        jnp.ones((6, 3)), h, np.array([False, True]), eco.Boundary(start, end)
    )
    assert p.anchor.shape == (3, 3) and p.pinned.shape == (6,)
    if start == "history":
        np.testing.assert_array_equal(p.anchor_valid, [False, True, True])
        np.testing.assert_array_equal(p.anchor[0], 0.0)  # missing row zeroed
    else:
        assert not np.asarray(p.anchor_valid).any()
    expect = np.zeros(6, bool)
    expect[-1] = end == "pinned"
    expect[0] = start == "first_waypoint"
    np.testing.assert_array_equal(p.pinned, expect)


def test_variants_share_shapes_and_stack():
    h = np.zeros((2, 3))
    probs = [
        boundary.make_problem(jnp.ones((6, 3)), h, None, eco.Boundary(s, e))
        for s, e in itertools.product(boundary.STARTS, boundary.ENDS)
    ]
    stacked = jax.tree.map(lambda *a: jnp.stack(a), *probs)
    assert stacked.pinned.shape == (4, 6)


def test_apply_pins_is_exact():
    ref = jnp.asarray(np.random.default_rng(0).normal(size=(5, 3)))
    p = boundary.make_problem(ref, None, None, eco.Boundary("first_waypoint", "pinned"))
    x = boundary.apply_pins(ref + 1.0, p)
    np.testing.assert_array_equal(np.asarray(x)[[0, -1]], np.asarray(ref)[[0, -1]])
    np.testing.assert_array_equal(np.asarray(x)[1:-1], np.asarray(ref + 1.0)[1:-1])
    assert float(boundary.pin_penalty(ref + 1.0, p)) == pytest.approx(0.5 * 6)


def test_bad_boundary_names_field():
    with pytest.raises(ValueError, match="boundary.start"):
        boundary.check_boundary(eco.Boundary("hist", "pinned"))
    with pytest.raises(ValueError, match="boundary.end"):
        boundary.check_boundary(eco.Boundary("history", "loose"))
