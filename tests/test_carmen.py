import bz2

import numpy as np
import pytest

from service.carmen import LogFormatError, OdomRecord, ScanRecord, _repair_stamps, read_carmen

pytestmark = pytest.mark.realdata


def test_intel_head_is_read_in_file_order(intel_head):
    scans = intel_head.scans
    assert len(scans) > 500
    assert all(s.ranges.dtype == np.float32 and len(s.ranges) == 180 for s in scans)
    assert [s.seq for s in scans] == list(range(len(scans)))
    assert len(intel_head.odometry) > len(scans)
    assert not intel_head.odom_from_laser


def test_repaired_stamps_are_monotonic_per_stream_and_written_ones_kept(intel_head):
    for stream in (intel_head.scans, intel_head.odometry):
        t = np.array([r.stamp for r in stream])
        assert np.all(np.diff(t) >= 0)
    # The log's own text is kept for reporting (the relations use it).
    written = np.array([s.stamp_written for s in intel_head.scans])
    assert np.any(np.diff(written) < 0)
    assert intel_head.repaired_stamps > 0


def test_leading_zero_repair():
    # .845370 was .084537: it exceeds its successor, the repaired value fits.
    out, n = _repair_stamps(["10.883866", "11.845370", "11.244112", "11.444983"])
    assert n == 1
    assert out == pytest.approx([10.883866, 11.084537, 11.244112, 11.444983])


def test_robotlaser_log_takes_odometry_from_laser_lines(data_dir):
    log = read_carmen(data_dir / "carmen" / "fr-clinic_robotlaser.clf.bz2", max_seconds=400)
    assert log.odom_from_laser
    assert len(log.odometry) == len(log.scans) > 10
    s = log.scans[0]
    assert s.angle_increment == pytest.approx(np.radians(1.0), rel=1e-3)


def test_plain_and_gz_and_bad_lines(tmp_path):
    text = ("ODOM 0 0 0 0 0 0 1.0 host 0\n"
            "FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 1.1 host 0\n")
    p = tmp_path / "a.clf"
    p.write_text(text)
    log = read_carmen(p, fov_deg=2.0)  # 3 beams is no SICK mode: the field of view must be stated
    assert isinstance(log.records[0], OdomRecord) and isinstance(log.records[1], ScanRecord)
    bad = tmp_path / "b.clf.bz2"
    bad.write_bytes(bz2.compress(b"FLASER 3 1.0 2.0\n"))
    with pytest.raises(LogFormatError):  # no readable line at all
        read_carmen(bad)
