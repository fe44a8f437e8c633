"""The CARMEN reader (formats/carmen.py).

Synthetic logs are ray-cast in a known room (a 10 x 6 m rectangle with a doorway, so that
some beams see nothing) from known poses, for every laser configuration a real log can
carry; whatever the configuration, the scans' points must land on the room's walls.
The real-data tests check that the shared logs read exactly as the original reader read
them (fingerprints recorded from it before the reader was extended)."""

import bz2
import gzip
import hashlib
import logging
import math

import numpy as np
import pytest

from formats.carmen import (DEFAULT_RANGE_MAX, LogFormatError, OdomRecord, ScanRecord, _repair_stamps,
                            read_carmen)
from frontends.scan2d import ranges_to_points

realdata = pytest.mark.realdata

# --------------------------------------------------------------------------- a known room

DOOR = 0.75  # half width of the doorway in the wall x = 6
WALLS = np.array([[(-4, -3), (6, -3)], [(6, -3), (6, -DOOR)], [(6, DOOR), (6, 3)],
                  [(6, 3), (-4, 3)], [(-4, 3), (-4, -3)]], float)
POSES = [(0.0, 0.0, 0.0), (1.0, 0.5, 0.3), (2.5, -1.0, 1.2), (-1.5, 1.0, -2.5), (3.0, 0.2, 3.0),
         (-2.5, -1.5, 0.8), (0.5, -0.5, -0.2), (-3.0, 0.0, 0.05)]
FRONT = (0.15, 0.0, 0.0)
REAR = (-0.2, 0.0, math.pi)


def compose(a, b):
    c, s = math.cos(a[2]), math.sin(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2])


def cast(origin, angles) -> np.ndarray:
    """Distance from origin (x, y) along each world angle to the first wall (inf: none)."""
    d = np.column_stack([np.cos(angles), np.sin(angles)])
    best = np.full(len(angles), np.inf)
    for a, b in WALLS:
        e, r = b - a, a - np.asarray(origin)
        det = -d[:, 0] * e[1] + e[0] * d[:, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-r[0] * e[1] + e[0] * r[1]) / det
            u = (d[:, 0] * r[1] - d[:, 1] * r[0]) / det
        hit = (np.abs(det) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        best = np.where(hit & (t < best), t, best)
    return best


def wall_distance(points: np.ndarray) -> np.ndarray:
    """Distance of each world point to the nearest wall segment."""
    out = np.full(len(points), np.inf)
    for a, b in WALLS:
        e = b - a
        u = np.clip(((points - a) @ e) / (e @ e), 0, 1)
        out = np.minimum(out, np.linalg.norm(points - (a + u[:, None] * e), axis=1))
    return out


def beams(robot, mount, start_deg, step_deg, n, sensor_max, code) -> tuple[list[str], int]:
    """Ranges as a logger writes them (cm), ``code`` where nothing is within sensor_max;
    and the number of real returns."""
    laser = compose(robot, mount)
    d = cast(laser[:2], laser[2] + np.radians(start_deg + step_deg * np.arange(n)))
    hit = np.round(d, 2) < sensor_max  # as written: 5.597 m is written 5.60, the maximum
    return [f"{v:.2f}" if h else f"{code:g}" for v, h in zip(d, hit)], int(hit.sum())


def old_line(kind, robot, mount, n, start_deg, step_deg, stamp, sensor_max=80.0, code=81.91):
    r, hits = beams(robot, mount, start_deg, step_deg, n, sensor_max, code)
    laser = compose(robot, mount)
    pose = " ".join(f"{v:.6f}" for v in (*laser, *robot))
    return f"{kind} {n} {' '.join(r)} {pose} {stamp} testhost 0.0", hits


def header_line(kind, robot, mount, n, start, res, max_range, stamp, code=None):
    """ROBOTLASERn (poses) or RAWLASERn (none): the header's start angle and resolution are the truth."""
    r, hits = beams(robot, mount, math.degrees(start), math.degrees(res), n, max_range,
                    max_range + 0.01 if code is None else code)
    head = f"{kind} 0 {start:.6f} {(n - 1) * res:.6f} {res:.6f} {max_range:.6f} 0.010000 0 {n} {' '.join(r)} 0"
    if kind.startswith("ROBOTLASER"):
        laser = compose(robot, mount)
        head += " " + " ".join(f"{v:.6f}" for v in (*laser, *robot)) + " 0.0 0.0 0.55 0.05 0.0"
    return f"{head} {stamp} testhost 0.0", hits


def odom_line(robot, stamp):
    return f"ODOM {robot[0]:.6f} {robot[1]:.6f} {robot[2]:.6f} 0.0 0.0 0.0 {stamp} testhost 0.0"


def stamps(k, t0=1.0e9, dt=0.2):
    return f"{t0 + k * dt:.6f}"


def write(path, lines):
    text = "\n".join(lines) + "\n"
    if path.name.endswith(".gz"):
        with gzip.open(path, "wt") as f:
            f.write(text)
    elif path.name.endswith(".bz2"):
        with bz2.open(path, "wt") as f:
            f.write(text)
    else:
        path.write_text(text)
    return path


def old_log(path, n, start_deg, step_deg, kind="FLASER", mount=FRONT, poses=POSES, **kw):
    lines, hits = ["# synthetic CARMEN log", "PARAM robot_frontlaser_offset 0.15 nohost 0"], []
    for k, robot in enumerate(poses):
        lines.append(odom_line(robot, stamps(k)))
        line, h = old_line(kind, robot, mount, n, start_deg, step_deg, stamps(k, 1.0e9 + 0.1), **kw)
        lines.append(line)
        hits.append(h)
    return write(path, lines), hits


def world_points(scan: ScanRecord) -> np.ndarray:
    """The scan's returns (those the reader's range_max keeps) in the world, through its odometry pose."""
    p = ranges_to_points(scan.ranges, scan.angle_min, scan.angle_increment, 0.0, scan.range_max, scan.mount)
    x, y, th = scan.odom
    c, s = math.cos(th), math.sin(th)
    return np.column_stack([x + c * p[:, 0] - s * p[:, 1], y + s * p[:, 0] + c * p[:, 1]])


def assert_on_walls(log, hits, tol=0.02):
    scans = log.scans
    assert len(scans) == len(hits)
    for scan, h in zip(scans, hits):
        pts = world_points(scan)
        assert len(pts) == h  # every return, no code became a point
        assert wall_distance(pts).max() < tol


# --------------------------------------------------------------------------- beam geometry

# beams -> (start, step) in degrees, as the SICK LMS measures them
SICK = {180: (-90, 1.0), 181: (-90, 1.0), 360: (-90, 0.5), 361: (-90, 0.5), 720: (-90, 0.25), 721: (-90, 0.25),
        100: (-50, 1.0), 101: (-50, 1.0), 200: (-50, 0.5), 201: (-50, 0.5), 400: (-50, 0.25), 401: (-50, 0.25)}


@pytest.mark.parametrize("n", sorted(SICK))
def test_sick_counts_land_on_the_walls(tmp_path, n):
    start, step = SICK[n]
    path, hits = old_log(tmp_path / "a.clf", n, start, step)
    log = read_carmen(path)
    assert log.laser_type == "FLASER" and log.bad_lines == 0 and len(log.scans) == len(POSES)
    s = log.scans[0]
    assert s.angle_min == float(np.float32(math.radians(start)))
    assert s.angle_increment == pytest.approx(math.radians(step), abs=1e-7)
    assert s.angle_increment == float(np.float32(s.angle_increment))  # float32, as ROS carries it
    assert_on_walls(log, hits)


def test_180_and_360_beams_keep_the_old_convention_bit_for_bit(tmp_path):
    for n in (180, 360):
        path, _ = old_log(tmp_path / f"{n}.clf", n, *SICK[n])
        s = read_carmen(path).scans[0]
        assert s.angle_min == float(np.float32(-math.pi / 2))
        assert s.angle_increment == float(np.float32(math.pi / n))


def test_a_361_log_read_with_1_deg_steps_misses_the_walls(tmp_path):
    """The held-out failure: 361 beams taken at 1 deg spanned 360 deg. The wall check sees it."""
    path, _ = old_log(tmp_path / "a.clf", 361, -90, 0.5)
    wrong = read_carmen(path, fov_deg=360.0)
    assert max(wall_distance(world_points(s)).max() for s in wrong.scans) > 0.5


@pytest.mark.parametrize("n,fov,start,step", [(270, 270.0, -135, 1.0), (541, 270.0, -135, 0.5),
                                              (181, 180.0, -90, 1.0), (240, 240.0, -120, 1.0)])
def test_fov_option_for_other_counts(tmp_path, n, fov, start, step):
    path, hits = old_log(tmp_path / "a.clf", n, start, step)
    assert_on_walls(read_carmen(path, fov_deg=fov), hits)


def test_a_count_of_unknown_field_of_view_is_refused_with_its_line(tmp_path):
    path, _ = old_log(tmp_path / "a.clf", 270, -135, 1.0)
    with pytest.raises(LogFormatError, match=r"a\.clf:4: FLASER with 270 beams.*fov_deg"):
        read_carmen(path)
    with pytest.raises(ValueError):
        read_carmen(path, fov_deg=0.0)


def test_a_stray_count_in_a_known_log_is_a_bad_line(tmp_path):
    path, hits = old_log(tmp_path / "a.clf", 361, -90, 0.5)
    lines = path.read_text().splitlines()
    stray, _ = old_line("FLASER", POSES[0], FRONT, 250, -90, 0.5, stamps(2, 1.0e9 + 0.15))
    lines.insert(8, stray)  # line 9
    write(path, lines)
    log = read_carmen(path)
    assert log.bad_lines == 1 and log.bad_line_samples[0][0] == 9 and "250 beams" in log.bad_line_samples[0][1]
    assert_on_walls(log, hits)


def test_rear_laser(tmp_path):
    """RLASER (rear, facing back) next to FLASER: the front by default, the rear with laser=2."""
    lines, front, rear = [], [], []
    for k, robot in enumerate(POSES):
        lines.append(odom_line(robot, stamps(k)))
        line, h = old_line("FLASER", robot, FRONT, 181, -90, 1.0, stamps(k, 1.0e9 + 0.05))
        lines.append(line)
        front.append(h)
        line, h = old_line("RLASER", robot, REAR, 361, -90, 0.5, stamps(k, 1.0e9 + 0.1))
        lines.append(line)
        rear.append(h)
    path = write(tmp_path / "a.clf", lines)
    log = read_carmen(path)
    assert log.laser_type == "FLASER" and log.skipped_types == {"RLASER": len(POSES)}
    assert_on_walls(log, front)
    log = read_carmen(path, laser=2)
    assert log.laser_type == "RLASER" and log.skipped_types == {"FLASER": len(POSES)}
    mx, my, mth = log.scans[0].mount
    assert (mx, my, math.cos(mth)) == pytest.approx((-0.2, 0.0, -1.0), abs=1e-6)  # behind, facing back
    assert_on_walls(log, rear)


# --------------------------------------------------------------------------- ROBOTLASER1 / RAWLASER1 headers


@pytest.mark.parametrize("n,start,res,max_range", [
    (181, -1.570796, 0.017453, 81.9),    # fr-clinic's SICK, both ends
    (180, -1.566433, 0.017453, 81.9),    # fr-clinic's interleaved quarter-degree scans
    (683, -2.094395, 0.006136, 5.6),     # a Hokuyo URG: 240 deg, 5.6 m
    (361, -1.570796, 0.008727, 8.0),     # a SICK at 8 m, 0.5 deg
])
def test_robotlaser_geometry_and_max_range_come_from_its_header(tmp_path, n, start, res, max_range):
    lines, hits = [], []
    for k, robot in enumerate(POSES):
        line, h = header_line("ROBOTLASER1", robot, FRONT, n, start, res, max_range, stamps(k))
        lines.append(line)
        hits.append(h)
    log = read_carmen(write(tmp_path / "a.clf", lines))
    assert log.laser_type == "ROBOTLASER1" and log.odom_from_laser and len(log.odometry) == len(POSES)
    s = log.scans[0]
    assert (s.angle_min, s.angle_increment) == (float(np.float32(start)), float(np.float32(res)))
    assert max_range - 1e-5 < s.range_max < max_range  # the maximum itself is no return
    assert s.mount == pytest.approx(FRONT, abs=1e-6)
    assert_on_walls(log, hits)


def test_header_max_range_written_as_the_value_itself_is_no_return(tmp_path):
    lines, hits = [], []
    for k, robot in enumerate(POSES):
        line, h = header_line("ROBOTLASER1", robot, FRONT, 683, -2.094395, 0.006136, 5.6, stamps(k), code=5.6)
        lines.append(line)
        hits.append(h)
    log = read_carmen(write(tmp_path / "a.clf", lines))
    assert sum(np.count_nonzero(s.ranges == np.float32(5.6)) for s in log.scans) > 0
    assert_on_walls(log, hits)


def test_rawlaser_takes_its_pose_from_the_odometry_and_its_mount_from_param(tmp_path):
    lines, hits = ["PARAM robot_frontlaser_offset 0.15 nohost 0"], []
    for k, robot in enumerate(POSES):
        t = 1.0e9 + k
        lines.append(odom_line(robot, f"{t - 0.05:.6f}"))
        line, h = header_line("RAWLASER1", robot, FRONT, 361, -1.570796, 0.008727, 81.9, f"{t:.6f}")
        lines.append(line)
        hits.append(h)
        lines.append(odom_line(robot, f"{t + 0.05:.6f}"))
    log = read_carmen(write(tmp_path / "a.clf", lines))
    assert log.laser_type == "RAWLASER1" and not log.odom_from_laser and log.params["robot_frontlaser_offset"] == "0.15"
    assert log.scans[0].mount == pytest.approx(FRONT)
    assert_on_walls(log, hits)


def test_a_raw_copy_of_the_laser_is_skipped_and_counted(tmp_path):
    lines, hits = [], []
    for k, robot in enumerate(POSES):
        line, h = header_line("ROBOTLASER1", robot, FRONT, 181, -1.570796, 0.017453, 81.9, stamps(k))
        raw, _ = header_line("RAWLASER1", robot, FRONT, 181, -1.570796, 0.017453, 81.9, stamps(k))
        lines += [raw, line]
        hits.append(h)
    log = read_carmen(write(tmp_path / "a.clf", lines))
    assert log.laser_type == "ROBOTLASER1" and log.skipped_types == {"RAWLASER1": len(POSES)}
    assert_on_walls(log, hits)


# --------------------------------------------------------------------------- no-return codes

ALONG = [(-3.0 + 0.8 * k, 0.1 * (k % 3 - 1), 0.05 * (k % 5 - 2)) for k in range(8)]  # facing the doorway


@pytest.mark.parametrize("code,sensor_max", [(81.91, 80.0), (8.191, 8.0), (50.0, 50.0), (80.0, 80.0), (81.83, 80.0)])
def test_max_range_codes_are_no_return(tmp_path, code, sensor_max):
    path, hits = old_log(tmp_path / "a.clf", 361, -90, 0.5, poses=ALONG, sensor_max=sensor_max, code=code)
    log = read_carmen(path)
    assert log.max_range_code == float(np.float32(code))
    assert all(code - 1e-5 < s.range_max < code for s in log.scans)
    assert sum(np.count_nonzero(s.ranges == np.float32(code)) for s in log.scans) >= len(ALONG)
    assert_on_walls(log, hits)
    # The wire model agrees: values beyond range_max are no return.
    from service.replay import _scan
    for s in log.scans:
        assert np.count_nonzero(_scan(s, "laser").valid_mask()) == len(world_points(s))


def test_without_a_code_the_old_maximum_stays(tmp_path):
    """Facing away from the doorway every beam returns: the scans' maxima never repeat, no code is guessed."""
    away = [(0.0, 0.0, math.pi), (1.0, 0.5, math.pi - 0.2), (2.0, -1.0, math.pi + 0.3), (-1.0, 0.3, math.pi + 0.1)]
    path, hits = old_log(tmp_path / "a.clf", 181, -90, 1.0, poses=away)
    assert "81.91" not in path.read_text()
    log = read_carmen(path)
    assert log.max_range_code is None and all(s.range_max == DEFAULT_RANGE_MAX for s in log.scans)
    assert_on_walls(log, hits)


# --------------------------------------------------------------------------- stamps


def clocked_log(path, scan_stamps, odom_stamps, n=181):
    """Odometry line then scan line per pose, with the stamps as given (texts)."""
    lines, hits = [], []
    for k, robot in enumerate(POSES):
        lines.append(odom_line(robot, odom_stamps[k]))
        line, h = old_line("FLASER", robot, FRONT, n, -90, 1.0, scan_stamps[k])
        lines.append(line)
        hits.append(h)
    return write(path, lines), hits


def wire_accepts(log):
    from service.replay import _odometry, _scan
    for r in log.records:
        _scan(r, "laser") if isinstance(r, ScanRecord) else _odometry(r)


def test_a_clock_that_starts_at_zero_is_shifted(tmp_path):
    n = len(POSES)
    path, hits = clocked_log(tmp_path / "a.clf", [f"{0.2 * k + 0.1:.6f}" for k in range(n)],
                             [f"{0.2 * k:.6f}" for k in range(n)])
    log = read_carmen(path)
    assert log.stamp_offset == 1.0 and log.bad_lines == 0 and not log.file_order
    assert log.records[0].stamp == 1.0 and log.records[0].stamp_written == 0.0
    assert [s.stamp - s.stamp_written for s in log.scans] == pytest.approx([1.0] * n)
    wire_accepts(log)
    assert_on_walls(log, hits)


@pytest.mark.parametrize("where", [0, 3, len(POSES) - 1])
def test_one_odom_stamped_zero_in_a_real_clock_is_skipped(tmp_path, where):
    n = len(POSES)
    odom = [stamps(k) for k in range(n)]
    odom[where] = "0.000000"
    path, hits = clocked_log(tmp_path / "a.clf", [stamps(k, 1.0e9 + 0.1) for k in range(n)], odom)
    log = read_carmen(path)
    assert log.stamp_glitches == 1 and log.bad_lines == 1 and log.stamp_offset == 0.0
    assert log.bad_line_samples[0][0] == 2 * where + 1 and "glitch" in log.bad_line_samples[0][1]
    assert len(log.odometry) == n - 1 and min(r.stamp for r in log.records) > 1.0e9 - 1
    wire_accepts(log)
    assert_on_walls(log, hits)


def test_a_scan_stamped_far_off_and_back_is_skipped(tmp_path):
    n = len(POSES)
    scan = [stamps(k, 1.0e9 + 0.1) for k in range(n)]
    scan[4] = "1000005000.000000"
    path, hits = clocked_log(tmp_path / "a.clf", scan, [stamps(k) for k in range(n)])
    log = read_carmen(path)
    assert log.stamp_glitches == 1 and len(log.scans) == n - 1
    assert_on_walls(log, hits[:4] + hits[5:])


@pytest.mark.parametrize("written", ["zero", "equal", "backwards"])
def test_unusable_stamps_run_in_file_order_with_one_warning(tmp_path, caplog, written):
    n = len(POSES)
    text = {"zero": ["0.000000"] * n, "equal": ["1234.500000"] * n,
            "backwards": [f"{5000 - 3.0 * k:.6f}" for k in range(n)]}[written]
    path, hits = clocked_log(tmp_path / "a.clf", text, text)
    with caplog.at_level(logging.WARNING, logger="zenloc.carmen"):
        log = read_carmen(path)
    assert log.file_order and log.scan_period == 0.2
    assert [r.message for r in caplog.records if r.name == "zenloc.carmen"] == log.warnings
    assert len(log.warnings) == 1 and "file order" in log.warnings[0]
    t = [s.stamp for s in log.scans]
    assert np.diff(t) == pytest.approx([0.2] * (n - 1)) and t[0] > 0
    assert all(np.diff([r.stamp for r in log.records]) > 0)  # odometry between the scans
    assert [s.stamp_written for s in log.scans] == [float(v) for v in text]
    wire_accepts(log)
    assert_on_walls(log, hits)
    slow = read_carmen(path, scan_period=0.5)
    assert np.diff([s.stamp for s in slow.scans]) == pytest.approx([0.5] * (n - 1))


def test_leading_zero_repair_in_a_log(tmp_path):
    """Intel's damage: .845370 written for .084537; motion gets the repaired stamp, reports the written one."""
    scan = ["10.883866", "11.845370", "11.244112", "11.444983", "11.645000", "11.845001", "12.045000", "12.245000"]
    odom = [f"{float(s) - 0.05:.6f}" for s in ["10.883866", "11.084537"] + scan[2:]]
    path, _ = clocked_log(tmp_path / "a.clf", scan, odom)
    log = read_carmen(path)
    assert log.repaired_stamps == 1 and log.stamp_glitches == 0 and log.bad_lines == 0
    assert log.scans[1].stamp == pytest.approx(11.084537) and log.scans[1].stamp_written == 11.84537
    assert all(np.diff([s.stamp for s in log.scans]) >= 0)


def test_leading_zero_repair():
    # .845370 was .084537: it exceeds its successor, the repaired value fits.
    out, n = _repair_stamps(["10.883866", "11.845370", "11.244112", "11.444983"])
    assert n == 1
    assert out == pytest.approx([10.883866, 11.084537, 11.244112, 11.444983])


# --------------------------------------------------------------------------- other lines


def test_unknown_message_types_are_skipped_and_counted(tmp_path, caplog):
    path, hits = old_log(tmp_path / "a.clf", 181, -90, 1.0)
    lines = path.read_text().splitlines()
    extra = ["SYNC tag1 1000000000.01 testhost 0", "TRUEPOS 1 2 0.1 1 2 0.1 1000000000.02 testhost 0",
             "NMEA-GGA 0 1 N 2 E 1 5 1.0 100 1 1 1 0 1000000000.03 testhost 0",
             "SONAR 0.5 24 " + " ".join(["1.0"] * 24) + " 1000000000.04 testhost 0",
             "BUMPER 2 0 0 1000000000.05 testhost 0", "POSITIONLASER 1 0 0 0 1000000000.06 testhost 0",
             "RAWLASER1 0 -1.570796 3.141593 0.017453 81.9 0.01 0 2 1.0 1.0 0 1000000000.07 testhost 0",
             "SYNC tag2 1000000000.08 testhost 0"]
    write(path, lines[:5] + extra + lines[5:])
    with caplog.at_level(logging.WARNING, logger="zenloc.carmen"):
        log = read_carmen(path)
    assert log.skipped_types == {"PARAM": 1, "SYNC": 2, "TRUEPOS": 1, "NMEA-GGA": 1, "SONAR": 1, "BUMPER": 1,
                                 "POSITIONLASER": 1, "RAWLASER1": 1}
    assert log.bad_lines == 0 and not caplog.records and log.params == {"robot_frontlaser_offset": "0.15"}
    assert_on_walls(log, hits)


def test_bad_lines_are_skipped_counted_and_warned_once(tmp_path, caplog):
    path, hits = old_log(tmp_path / "a.clf", 181, -90, 1.0)
    lines = path.read_text().splitlines()
    good, _ = old_line("FLASER", POSES[0], FRONT, 181, -90, 1.0, "1000000000.150000")
    words = good.split()
    bad = {
        5: "FLASER 181 1.00 2.00 3.00",                                           # truncated
        7: " ".join(words[:10] + ["abc"] + words[11:]),                           # non-numeric range
        9: " ".join(words[:2] + ["1.00"] * 4 + words[2:]),                        # 4 values too many
        11: "ODOM 1.0 2.0 x 0 0 0 1000000000.250000 testhost 0",                  # non-numeric pose
        13: "%%%% \x7f garbage ~~",                                                # no message at all
        15: "ODOM 1.0 2.0",                                                        # truncated
    }
    for at in sorted(bad):
        lines.insert(at - 1, bad[at])
    text = "\n".join(lines) + "\n" + good[: len(good) // 2]  # the log ends in the middle of a line
    path.write_text(text)
    last = len(lines) + 1
    with caplog.at_level(logging.WARNING, logger="zenloc.carmen"):
        log = read_carmen(path)
    assert log.bad_lines == 7 and [n for n, _ in log.bad_line_samples] == sorted(bad) + [last]
    reasons = dict(log.bad_line_samples)
    assert "truncated" in reasons[5] and "'abc' is not a number" in reasons[7] and "wrong count" in reasons[9]
    assert "'x' is not a number" in reasons[11] and "not a CARMEN message" in reasons[13]
    warned = [r for r in caplog.records if r.name == "zenloc.carmen"]
    assert len(warned) == 1 and "skipped 7 bad lines" in warned[0].message and "line 5" in warned[0].message
    assert_on_walls(log, hits)  # every good line read
    with pytest.raises(LogFormatError, match=r"a\.clf:5: "):
        read_carmen(path, strict=True)


def test_a_log_with_no_readable_line_is_an_error(tmp_path):
    bad = tmp_path / "b.clf.bz2"
    bad.write_bytes(bz2.compress(b"FLASER 3 1.0 2.0\n"))
    with pytest.raises(LogFormatError, match="no readable line"):
        read_carmen(bad)


@pytest.mark.parametrize("suffix", [".clf.gz", ".clf.bz2"])
def test_compressed_logs_read_as_plain(tmp_path, suffix):
    plain, hits = old_log(tmp_path / "a.clf", 361, -90, 0.5)
    packed = write(tmp_path / f"a{suffix}", plain.read_text().splitlines())
    a, b = read_carmen(plain), read_carmen(packed)
    assert [type(r) for r in a.records] == [type(r) for r in b.records]
    for x, y in zip(a.scans, b.scans):
        assert (x.stamp, x.angle_min, x.angle_increment, x.range_max) == (y.stamp, y.angle_min, y.angle_increment,
                                                                            y.range_max)
        np.testing.assert_array_equal(x.ranges, y.ranges)
    assert_on_walls(b, hits)


def test_plain_and_gz_and_bad_lines(tmp_path):
    text = ("ODOM 0 0 0 0 0 0 1.0 host 0\n"
            "FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 1.1 host 0\n")
    p = tmp_path / "a.clf"
    p.write_text(text)
    log = read_carmen(p, fov_deg=2.0)  # 3 beams is no SICK mode: the field of view must be stated
    assert isinstance(log.records[0], OdomRecord) and isinstance(log.records[1], ScanRecord)
    assert log.scans[0].angle_increment == float(np.float32(math.radians(1.0)))


def test_nan_inf_and_negative_ranges_are_no_return(tmp_path):
    p = tmp_path / "a.clf"
    p.write_text("FLASER 5 1.0 nan inf -1.0 2.0 0 0 0 0 0 0 1.1 host 0\n")
    s = read_carmen(p, fov_deg=4.0).scans[0]
    assert s.ranges.tolist() == [1.0, 0.0, 0.0, 0.0, 2.0] and s.ranges.dtype == np.float32


def test_max_seconds_cuts_at_the_first_record_beyond(tmp_path):
    path, _ = old_log(tmp_path / "a.clf", 181, -90, 1.0)
    log = read_carmen(path, max_seconds=0.55)  # odometry at 0, 0.2, ...; scans at 0.1, 0.3, ...
    assert len(log.scans) == 3 and len(log.odometry) == 3 and log.duration <= 0.55


# --------------------------------------------------------------------------- the shared real logs


def fingerprint(log) -> str:
    """sha256 of what every record carries but range_max (the value that changed)."""
    h = hashlib.sha256()
    for r in log.records:
        if isinstance(r, ScanRecord):
            h.update(np.array([r.stamp, r.stamp_written, r.seq, r.angle_min, r.angle_increment, *r.odom, *r.laser,
                               *r.mount], np.float64).tobytes())
            h.update(np.ascontiguousarray(r.ranges, np.float32).tobytes())
        else:
            h.update(np.array([r.stamp, r.stamp_written, r.x, r.y, r.theta, np.nan if r.tv is None else r.tv,
                               np.nan if r.rv is None else r.rv], np.float64).tobytes())
    return h.hexdigest()


# Recorded from the reader before it learnt the laser modes (commit 5b7dc1b), on the full logs:
# scans, odometry records, repaired stamps, fingerprint, the range_max it gave every scan.
ORIGINAL = {
    "intel": (13631, 26915, 2811, "16c8a6d6910a3bd5ea99a547d0b6d12afe35e33047ee142fe1077636734482b4", 80.0),
    "fr079": (4934, 8951, 0, "a045a8fada10a7d163ce3a2ad593b10b2eccbf2fd44a3499d01e2181797787c4", 80.0),
    "fr-clinic_robotlaser": (6917, 6917, 0, "a7f7a0f9d7abc385c47266f982406ff4292ccaa874de74d5845371dbb54c4c16", 81.9),
}


@realdata
@pytest.mark.parametrize("name", sorted(ORIGINAL))
def test_shared_logs_read_as_the_original_reader_read_them(data_dir, name):
    log = read_carmen(data_dir / "carmen" / f"{name}.clf.bz2")
    scans, odom, repaired, digest, old_max = ORIGINAL[name]
    assert (len(log.scans), len(log.odometry), log.repaired_stamps) == (scans, odom, repaired)
    assert fingerprint(log) == digest
    assert log.bad_lines == 0 and log.stamp_glitches == 0 and log.stamp_offset == 0.0 and not log.file_order
    # range_max moved from the old fixed value to just below the no-return code: no range lies
    # between the two, so every scan has the very same points (results are bit-identical).
    r = np.concatenate([s.ranges for s in log.scans])
    for s_max in {s.range_max for s in log.scans}:
        lo, hi = sorted((old_max, s_max))
        assert not np.any((r >= lo) & (r <= hi))


@realdata
def test_intel_head_is_read_in_file_order(intel_head):
    scans = intel_head.scans
    assert len(scans) > 500
    assert all(s.ranges.dtype == np.float32 and len(s.ranges) == 180 for s in scans)
    assert [s.seq for s in scans] == list(range(len(scans)))
    assert len(intel_head.odometry) > len(scans)
    assert not intel_head.odom_from_laser
    # Values of the original reader, exactly.
    s = scans[0]
    assert (s.angle_min, s.angle_increment) == (-1.5707963705062866, 0.01745329238474369)
    assert (s.stamp, s.stamp_written) == (976052857.33753, 976052857.33753)
    assert [float(v) for v in s.ranges[[0, 1, 90, -1]]] == [1.0700000524520874, 1.0700000524520874,
                                                            17.1200008392334, 1.0499999523162842]
    assert float(scans[3].ranges.astype(np.float64).sum()) == 1531.87002491951
    assert intel_head.laser_type == "FLASER" and intel_head.skipped_types == {"PARAM": 2}
    assert intel_head.max_range_code == float(np.float32(81.83))  # Intel's SICK code
    assert all(81.829 < s.range_max < 81.83 for s in scans)


@realdata
def test_repaired_stamps_are_monotonic_per_stream_and_written_ones_kept(intel_head):
    for stream in (intel_head.scans, intel_head.odometry):
        t = np.array([r.stamp for r in stream])
        assert np.all(np.diff(t) >= 0)
    # The log's own text is kept for reporting (the relations use it).
    written = np.array([s.stamp_written for s in intel_head.scans])
    assert np.any(np.diff(written) < 0)
    assert intel_head.repaired_stamps > 0


@realdata
def test_fr079_head_keeps_its_half_degree_geometry(data_dir):
    log = read_carmen(data_dir / "carmen" / "fr079.clf.bz2", max_seconds=60)
    s = log.scans[0]
    assert (len(s.ranges), s.angle_min, s.angle_increment) == (360, -1.5707963705062866, 0.008726646192371845)
    assert [float(v) for v in s.ranges[[0, 1, 180, -1]]] == [1.6699999570846558, 1.649999976158142,
                                                             10.09000015258789, 1.0]
    assert log.max_range_code == float(np.float32(81.91)) and log.skipped_types == {"PARAM": 187}


@realdata
def test_robotlaser_log_takes_odometry_and_geometry_from_its_lines(data_dir):
    log = read_carmen(data_dir / "carmen" / "fr-clinic_robotlaser.clf.bz2", max_seconds=400)
    assert log.odom_from_laser and log.laser_type == "ROBOTLASER1"
    assert len(log.odometry) == len(log.scans) > 10
    # Its header: 181 beams from -90 deg and 180-beam scans interleaved at quarter degrees, 0.017453 rad apart.
    starts = {len(s.ranges): set() for s in log.scans}
    for s in log.scans:
        starts[len(s.ranges)].add(s.angle_min)
        assert s.angle_increment == float(np.float32(0.017453))
        assert 81.8999 < s.range_max < 81.9
    assert starts[181] == {float(np.float32(-1.570796))}
    assert len(starts[180]) >= 2 and starts[180] <= {float(np.float32(v)) for v in (-1.566433, -1.562070, -1.557706)}
    s = log.scans[0]
    assert (s.angle_min, s.angle_increment, len(s.ranges)) == (-1.570796012878418, 0.01745299994945526, 181)
    # Its 81.91 m readings (beyond the header's 81.9) are no return.
    assert any(np.any(s.ranges == np.float32(81.91)) for s in log.scans)
    assert all(len(world_points(s)) == np.count_nonzero((s.ranges > 0) & (s.ranges < 81.9)) for s in log.scans[:50])
