import numpy as np

from eco_jax import frames


def test_to_ego_hand_computed(x64):
    origin = np.array([10.0, 5.0, np.pi / 2])
    world = np.array([[10.0, 7.0, np.pi / 2], [9.0, 5.0, np.pi]])
    ego = np.asarray(frames.to_ego(world, origin))
    # 2 m north of a north-facing car is 2 m ahead; 1 m west is 1 m to its left
    np.testing.assert_allclose(ego, [[2.0, 0.0, 0.0], [0.0, 1.0, np.pi / 2]], atol=1e-12)


def test_round_trip(x64):
    rng = np.random.default_rng(0)
    for _ in range(5):
        origin = rng.uniform(-50, 50, 3)
        poses = rng.uniform(-30, 30, (7, 3))
        poses[:, 2] = rng.uniform(-np.pi, np.pi, 7)
        back = np.asarray(frames.from_ego(frames.to_ego(poses, origin), origin))
        np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-9)
        np.testing.assert_allclose(np.cos(back[:, 2] - poses[:, 2]), 1.0, atol=1e-12)


def test_hugsim_frame():
    # HUGSIM: x right, y forward. A waypoint 5 m ahead and 1 m to the right ...
    hug = np.array([[1.0, 5.0]])
    ego = np.asarray(frames.from_hugsim(hug))
    np.testing.assert_allclose(ego, [[5.0, -1.0]])  # ... is x=5 forward, y=-1 (left is +y)
    np.testing.assert_allclose(np.asarray(frames.to_hugsim(ego)), hug)
    rng = np.random.default_rng(1)
    p = rng.normal(size=(3, 6, 2))
    np.testing.assert_allclose(np.asarray(frames.to_hugsim(frames.from_hugsim(p))), p)
