import numpy as np

from proto.se2 import between, compose, inverse, transform_points, wrap


def test_compose_inverse_between_agree():
    rng = np.random.default_rng(1)
    a = rng.uniform(-5, 5, (100, 3))
    b = rng.uniform(-5, 5, (100, 3))
    assert np.allclose(compose(a, inverse(a))[:, :2], 0, atol=1e-12)
    rel = between(a, b)
    back = compose(a, rel)
    assert np.allclose(back[:, :2], b[:, :2])
    assert np.allclose(wrap(back[:, 2] - b[:, 2]), 0, atol=1e-12)


def test_transform_points_matches_compose():
    pose = np.array([1.0, -2.0, 0.7])
    pts = np.array([[1.0, 0.0], [0.0, 2.0]])
    out = transform_points(pose, pts)
    ref = compose(np.tile(pose, (2, 1)), np.column_stack([pts, np.zeros(2)]))[:, :2]
    assert np.allclose(out, ref)
