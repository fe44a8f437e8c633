"""Localization mode through the service, over zenoh on loopback: map 150 s of Intel, save
the map with the map query, serve it frozen, localize a replay of the same segment, and
relocalize the robot by query."""

from __future__ import annotations

import numpy as np
import pytest

from proto import keys, wire
from proto.models import ErrorReply, RelocalizeResult2D
from service.cli import relations_within
from proto.errors import BadInput
from evaluation.relations import load_relations, relation_error
from client.robot import query_one
from service.replay import replay_carmen
from service.server import ZenlocService
from client.session import loopback_pair, open_session
from service.store import read_map

pytestmark = [pytest.mark.integration, pytest.mark.realdata, pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def intel_150(data_dir):
    from formats.carmen import read_carmen
    return read_carmen(data_dir / "carmen" / "intel.clf.bz2", max_seconds=150)


def _map_bytes(session, robot):
    for reply in session.get(keys.map(robot), timeout=30):
        assert reply.ok is not None, wire.decode(reply.err.payload.to_bytes(), expected=ErrorReply)
        return reply.ok.payload.to_bytes()
    raise AssertionError("no reply to the map query")


def test_map_save_serve_map_localize_and_relocalize(tmp_path, intel_150, data_dir):
    s1, r1 = loopback_pair()
    with ZenlocService(s1) as service, open_session(r1) as session:
        mapped = replay_carmen(session, "mapper", intel_150, timeout=60)
        data = _map_bytes(session, "mapper")
        assert service.robot_status("mapper").mode == "mapping"
        with pytest.raises(BadInput, match="not localizing"):  # a mapping robot has no saved map to search
            query_one(session, keys.relocalize("mapper"), RelocalizeResult2D, timeout=10)
    path = tmp_path / "intel.zlmap"
    path.write_bytes(data)
    m = read_map(path)
    assert m.robot == "mapper" and len(m.keyframes) > 30 and len(m.scans) == len(mapped.stamps)

    s2, r2 = loopback_pair()
    with ZenlocService(s2, map_file=str(path)) as service, open_session(r2) as session:
        loc = replay_carmen(session, "visitor", intel_150, timeout=60)
        status = service.robot_status("visitor")
        found = query_one(session, keys.relocalize("visitor"), RelocalizeResult2D, timeout=30)
        near = query_one(session, keys.relocalize("visitor") + "?x=%r;y=%r;theta=%r" % tuple(float(v) for v in loc.poses[-1]),
                         RelocalizeResult2D, timeout=30)
        with pytest.raises(BadInput):
            query_one(session, keys.relocalize("visitor") + "?x=1", RelocalizeResult2D, timeout=10)
        with pytest.raises(BadInput, match="localizes on a saved map"):
            _map_bytes_err = query_one(session, keys.map("visitor"), RelocalizeResult2D, timeout=10)  # noqa: F841
    assert loc.scans_acked == len(intel_150.scans) and loc.scans_refused == 0
    assert status.keyframes <= 20  # the window, not a growing graph
    assert status.mode == "localization" and status.localized and status.relocalizations >= 1
    rel = relations_within(load_relations(data_dir / "carmen" / "intel.relations"), loc.stamps)
    e_map = relation_error(mapped.stamps, mapped.poses, rel)
    e_loc = relation_error(loc.stamps, loc.poses, rel)
    assert e_loc.trans_mean <= 1.1 * e_map.trans_mean
    for r in (found, near):
        assert r.success, r.reason
        assert np.hypot(r.pose.x - loc.poses[-1, 0], r.pose.y - loc.poses[-1, 1]) < 0.3
        assert r.pose.source == "relocalize" and r.seconds < 5
