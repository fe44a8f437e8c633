"""End to end on real data: the first 400 s of the Intel Research Lab log (its first loop
relations start near 360 s), replayed by a robot session to the service session over
zenoh on loopback, scored on the ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from service.cli import relations_within
from evaluation.relations import load_relations, relation_error
from service.replay import replay_carmen
from service.server import ZenlocService
from client.session import loopback_pair, open_session


@pytest.mark.integration
@pytest.mark.realdata
@pytest.mark.timeout(300)
def test_intel_first_400_s_beats_odometry(intel_head, data_dir):
    service_settings, robot_settings = loopback_pair()
    with ZenlocService(service_settings) as service, open_session(robot_settings) as session:
        result = replay_carmen(session, "intel", intel_head, window=8, timeout=60, probe_latency=True)
        status = service.robot_status("intel")

    scans = intel_head.scans
    # every scan acked and processed, nothing refused, no error reply
    assert result.scans_sent == result.scans_acked == len(scans) == status.scans_processed
    assert result.scans_refused == 0 and result.errors == [] and status.errors_by_code == {}
    assert status.odom_received == len(intel_head.odometry)
    # one trajectory row per scan, under the stamps written in the log
    assert result.poses.shape == (len(scans), 3)
    np.testing.assert_array_equal(result.stamps, [s.stamp_written for s in scans])
    assert status.keyframes > 50

    relations = relations_within(load_relations(data_dir / "carmen" / "intel.relations"), result.stamps)
    assert len(relations) > 50
    ours = relation_error(result.stamps, result.poses, relations)
    odometry = relation_error(result.stamps, result.odom_poses, relations)
    print(f"\nzenloc   {ours.row()}\nodometry {odometry.row()}")
    # Odometry alone: ~0.33 m and ~5.6 deg here; zenloc must be far better on both.
    assert ours.trans_mean < 0.03 and ours.trans_mean < 0.2 * odometry.trans_mean
    assert ours.rot_mean_deg < 0.5 and ours.rot_mean_deg < 0.2 * odometry.rot_mean_deg
    assert np.percentile(ours.trans, 95) < 0.05

    # pose queries answered from the snapshot while the robot was busy
    assert result.pose_latency_ms is not None and len(result.pose_latency_ms) > 20
    assert np.median(result.pose_latency_ms) < 10.0
