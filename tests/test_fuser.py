import numpy as np

from proto.se2 import compose, wrap
from graph.fuser import PoseFuser


def test_fuser_tracks_odometry_and_corrections_with_honest_covariance():
    """Biased odometry, unbiased noisy corrections: the fused error is consistent with P."""
    rng = np.random.default_rng(5)
    f = PoseFuser()
    truth = np.zeros(3)
    odom = np.zeros(3)
    meas_sigma = np.array([0.03, 0.03, np.radians(1.0)])
    nees = []
    for k in range(2000):
        step = np.array([0.05, 0.0, 0.02 * np.sin(k / 50)])
        truth = compose(truth, step)
        odom = compose(odom, step * [1.02, 1, 1.05] + rng.normal(0, [0.002, 0.002, 0.002]))
        f.predict(odom, k * 0.05)
        if k % 5 == 0:
            z = truth + rng.normal(0, meas_sigma)
            f.correct(z, np.diag(meas_sigma ** 2))
        if k > 100:
            e = f.pose - truth
            e[2] = wrap(e[2])
            nees.append(e @ np.linalg.solve(f.covariance, e))
    assert 0.5 < np.mean(nees) < 8.0, np.mean(nees)
    assert np.hypot(*(f.pose[:2] - truth[:2])) < 0.1


def test_a_loop_closure_jump_is_softened_not_applied_at_once():
    f = PoseFuser()
    f.predict(np.zeros(3), 0.0)
    f.correct(np.zeros(3), np.diag([1e-4, 1e-4, 1e-5]))
    for k in range(1, 20):
        f.predict(np.array([0.01 * k, 0, 0]), 0.1 * k)
        f.correct(np.array([0.01 * k, 0, 0]), np.diag([1e-4, 1e-4, 1e-5]))
    before = f.pose.copy()
    # The graph now says the robot is 1 m away (a loop closed): no single step jumps there.
    f.predict(np.array([0.2, 0, 0]), 2.0)
    accepted = f.correct(np.array([1.2, 0, 0]), np.diag([1e-4, 1e-4, 1e-5]))
    step = np.hypot(*(f.pose[:2] - before[:2]))
    assert not accepted and f.softened == 1
    assert step < 0.5
    for k in range(150):
        f.predict(np.array([0.2, 0, 0]), 2.0 + k)
        f.correct(np.array([1.2, 0, 0]), np.diag([1e-4, 1e-4, 1e-5]))
    assert abs(f.pose[0] - 1.2) < 0.02  # it converges over a number of corrections
