import gtsam
import numpy as np

from proto.factors import RelativePoseFactor
from proto.se2 import between, compose
from graph.pose_graph import PoseGraph2D


def _square(n_side=20, step=0.5):
    poses = [np.zeros(3)]
    for k in range(4 * n_side):
        turn = np.pi / 2 if (k + 1) % n_side == 0 else 0.0
        poses.append(compose(poses[-1], [step, 0.0, turn]))
    return np.array(poses)


def test_loop_closure_pulls_a_drifted_square_back():
    truth = _square()
    rng = np.random.default_rng(3)
    cov = np.diag([0.02**2, 0.02**2, np.radians(1.0) ** 2])
    g = PoseGraph2D()
    est = truth[0].copy()
    for k in range(len(truth)):
        if k == 0:
            g.add_keyframe(0, 0.0, truth[0])
        else:
            d = between(truth[k - 1], truth[k]) + rng.normal(0, [0.02, 0.02, np.radians(1.0)])
            est = compose(est, d)
            g.add_keyframe(k, float(k), est, [RelativePoseFactor(k - 1, k, d, cov)])
        g.add_scan(float(k), k, np.zeros(3))
    drifted = np.hypot(*(g.poses()[-1, :2] - truth[-1, :2]))
    last = len(truth) - 1
    g.add_factors([RelativePoseFactor(0, last, between(truth[0], truth[last]),
                                      np.diag([1e-4, 1e-4, 1e-5]), "loop", robust=True)])
    closed = np.hypot(*(g.poses()[-1, :2] - truth[-1, :2]))
    assert closed < 0.2 * drifted and closed < 0.05
    stamps, traj = g.trajectory()
    assert len(stamps) == len(truth) and traj.shape == (len(truth), 3)
    # iSAM2 agrees with a batch optimization of the same graph.
    batch_graph = gtsam.NonlinearFactorGraph()
    for i in range(g.isam.getFactorsUnsafe().size()):
        f = g.isam.getFactorsUnsafe().at(i)
        if f is not None:
            batch_graph.add(f)
    batch = gtsam.LevenbergMarquardtOptimizer(batch_graph, g.isam.calculateEstimate()).optimize()
    diff = gtsam.utilities.extractPose2(batch) - g.poses()
    assert np.abs(diff[:, :2]).max() < 1e-3


def test_non_keyframe_scans_follow_their_keyframe():
    g = PoseGraph2D()
    g.add_keyframe(0, 0.0, [1.0, 2.0, np.pi / 2])
    g.add_scan(0.0, 0, np.zeros(3))
    g.add_scan(0.1, 0, [1.0, 0.0, 0.0])
    _, traj = g.trajectory()
    assert np.allclose(traj[1], [1.0, 3.0, np.pi / 2])


def test_bounded_covariance_keeps_factors_solvable():
    from graph.pose_graph import VARIANCE_RANGE, bounded_covariance
    bad = np.diag([1e12, -1.0, 1e-3])
    lam = np.linalg.eigvalsh(bounded_covariance(bad))
    assert lam.min() >= VARIANCE_RANGE[0] * 0.999 and lam.max() <= VARIANCE_RANGE[1] * 1.001
    assert np.all(np.diag(bounded_covariance(np.full((3, 3), np.nan))) == VARIANCE_RANGE[1])
    good = np.array([[2e-4, 5e-5, 0], [5e-5, 1e-4, 0], [0, 0, 1e-5]])
    assert np.allclose(bounded_covariance(good), good)


def test_relative_covariance_of_a_chain_is_its_factors_carried_along():
    from proto.se2 import adjoint, inverse
    step, q = np.array([0.5, 0.0, 0.1]), np.diag([1e-4, 4e-4, 1e-4])
    g = PoseGraph2D()
    g.add_keyframe(0, 0.0, np.zeros(3))
    pose = np.zeros(3)
    for k in range(1, 30):
        pose = compose(pose, step)
        g.add_keyframe(k, float(k), pose, [RelativePoseFactor(k - 1, k, step, q)])
    expected = np.zeros((3, 3))
    A = adjoint(inverse(step))
    for _ in range(17):                 # 3 -> 20
        expected = A @ expected @ A.T + q
    assert np.allclose(g.relative_covariance(3, 20), expected, atol=1e-9)
    # Either order of the keys: the pose of the second seen from the first.
    back = g.relative_covariance(20, 3)
    assert np.all(np.linalg.eigvalsh(back) > 0) and not np.allclose(back, expected)
    # A loop factor makes the two ends certain of each other.
    g.add_factors([RelativePoseFactor(3, 20, between(g.poses()[3], g.poses()[20]), np.diag([1e-6, 1e-6, 1e-7]),
                                      "loop", robust=True)])
    assert np.trace(g.relative_covariance(3, 20)) < 0.01 * np.trace(expected)
    trans, rot, loops = g.violations("loop")
    assert len(loops) == 1 and trans[0] < 1e-3 and rot[0] < 1e-3


def test_a_wrong_loop_is_found_by_the_tls_check_and_taken_out():
    from graph.loops import tls_outliers
    truth = _square()
    cov = np.diag([0.01**2, 0.01**2, np.radians(0.5) ** 2])
    g = PoseGraph2D()
    g.add_keyframe(0, 0.0, truth[0])
    for k in range(1, len(truth)):
        g.add_keyframe(k, float(k), truth[k], [RelativePoseFactor(k - 1, k, between(truth[k - 1], truth[k]), cov)])
    last = len(truth) - 1
    loop_cov = np.diag([1e-4, 1e-4, 1e-5])
    good = RelativePoseFactor(0, last, between(truth[0], truth[last]), loop_cov, "loop", robust=True)
    wrong = RelativePoseFactor(10, 50, between(truth[10], truth[50]) + [1.5, -1.0, 0.3], loop_cov, "loop", robust=True)
    g.add_factors([good, wrong])
    def off():
        return np.abs(between(truth, g.poses())).max()

    bent = off()
    err, loops = g.residuals("loop")
    assert tls_outliers(err, loops, 16.3) == [wrong]
    assert g.remove_factors([wrong]) == 1 and g.loop_closures == 1
    assert g.residuals("loop")[1] == [good] and g.removed == [wrong]
    assert off() < 0.1 * bent
    assert g.remove_factors([wrong]) == 0


def test_a_long_chain_without_loops_stays_solvable():
    """2,000 links of a corridor-like chain, no loop: the information matrix grows too poorly
    conditioned for iSAM2's Cholesky (it raised IndeterminateSystem near keyframe 1,628 here,
    2,471 on the Freiburg clinic log); the graph switches to QR and goes on, same estimate."""
    from proto.se2 import compose

    g = PoseGraph2D()
    pose = np.zeros(3)
    g.add_keyframe(0, 0.0, pose, [])
    cov = np.diag([7e-6, 5e-5, 1.2e-4])   # the clinic log's links
    truth = [pose]
    for k in range(1, 2000):
        delta = np.array([0.2, 0.0, 0.02 * np.sin(k / 50.0)])
        pose = compose(pose, delta)
        truth.append(pose)
        g.add_keyframe(k, float(k), pose, [RelativePoseFactor(k - 1, k, delta, cov, "scan")])
    assert g.factorization == "QR" and len(g) == 2000
    np.testing.assert_allclose(g.poses(), np.array(truth), atol=1e-6)
    sigma = np.sqrt(np.linalg.eigvalsh(g.marginal_covariance(1999)))
    assert sigma[-1] > 10.0          # honest: 400 m of corridor links without a loop
