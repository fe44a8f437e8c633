"""The real nodding-laser scans (3DTK sample data): reading them, and registering two."""

import numpy as np
import pytest

from frontends.registration3d import point_to_plane_rms, register_rigid
from formats.uos import euler_matrix_3dtk, read_uos_frames, read_uos_points, read_uos_pose


@pytest.fixture(scope="module")
def nodding(data_dir):
    d = data_dir / "nodding3d"
    return ([read_uos_points(d / f"scan{i:03d}.3d") for i in range(2)],
            [read_uos_pose(d / f"scan{i:03d}.pose") for i in range(2)],
            [read_uos_frames(d / f"scan{i:03d}.frames")[-1] for i in range(2)])


def test_euler_convention_is_3dtks():
    # 3DTK's EulerToMatrix4: R = Rx Ry Rz (column-major in its files)
    T = euler_matrix_3dtk([100.0, 0, 0], [0.0, 0.0, np.pi / 2])
    assert np.allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0]) and np.allclose(T[:3, 3], [1, 0, 0])


@pytest.mark.realdata
def test_reading_the_scans(nodding):
    points, odom, ref = nodding
    assert all(p.shape == (81360, 3) for p in points)
    assert np.abs(points[0]).max() < 33.0                           # config.ini: 3276 cm maximum
    # slam6d's registration and the odometry guess agree to a few cm / a degree
    d = np.linalg.inv(odom[1]) @ ref[1]
    assert np.linalg.norm(d[:3, 3]) < 0.05 and np.degrees(np.arccos((np.trace(d[:3, :3]) - 1) / 2)) < 1.5


@pytest.mark.realdata
def test_registration_explains_the_points_as_well_as_3dtk(nodding):
    (a, b), (o0, o1), (r0, r1) = nodding
    guess, reference = np.linalg.inv(o0) @ o1, np.linalg.inv(r0) @ r1
    res = register_rigid(a, b, guess)
    ours, _ = point_to_plane_rms(a, b, res.transform)
    theirs, _ = point_to_plane_rms(a, b, reference)
    odometry, _ = point_to_plane_rms(a, b, guess)
    assert ours <= theirs * 1.03 and ours < odometry
    d = np.linalg.inv(reference) @ res.transform
    assert np.linalg.norm(d[:3, 3]) < 0.03
    assert res.surfel.pairs > 100
