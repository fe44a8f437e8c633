"""The spinning-laser frontend on the simulator: sweep-to-sweep accuracy, deskewing, speed,
covariance honesty, and a drive of several minutes through the whole service.

    .venv/bin/python benchmarks/bench_sweeps.py [--passes 2] [--seed 1] [--no-service] [--markdown]

The drive is tests/sim3d.py's tour of its flat (two rooms and a door, furniture), done
``passes`` times with the chair moved for the second pass; the odometry over-states
rotation by 8 % (the seed's robot). Reported:
  - sweep-to-sweep relative pose error of the continuous-time match vs. odometry (median, p90);
  - the deskewed sweep's points against the true surfaces (median and p90 distance, per sweep);
  - match time per sweep pair (median, p90; the seed: 1.2 s; Bosse and Zlot: 5 s per s of data);
  - NEES of the factors' covariance (3 for an honest one) and the share inside the 95 % ellipsoid;
  - ATE of the graph's trajectory: the pipeline offline, and through zenoh on loopback
    (service process, robot session publishing odometry at 50 Hz and the sweeps, acked).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from report import print_table  # noqa: E402

from proto.se2 import between, wrap  # noqa: E402
from frontends.spin_geometry import from_message  # noqa: E402
from frontends.sweep3d import SweepFrontend  # noqa: E402
from proto.models import Odometry2D  # noqa: E402
from tests.sim3d import Drive, flat, simulate_drive, tour  # noqa: E402

CHI2_95_3DOF = 7.815


def make_drive(passes: int, seed: int) -> Drive:
    scene = flat(seed)
    wp = tour(scene, passes)
    # the chair moves between the passes: the second pass sees it elsewhere
    one_lap = simulate_drive(scene, tour(scene, 1), seed=seed)
    moved = scene.moved("chair", 0.6, -0.4)
    return simulate_drive(scene, wp, seed=seed, second_pass_scene=moved if passes > 1 else None,
                          second_pass_from=one_lap.duration if passes > 1 else None)


def messages(drive: Drive) -> list:
    """Odometry at its rate and the sweeps, in time order (a sweep after the odometry up to its stamp)."""
    odom = [Odometry2D(stamp=float(t), x=float(p[0]), y=float(p[1]), theta=float(p[2]))
            for t, p in zip(drive.odom_stamps, drive.odom_poses)]
    out = odom + list(drive.sweeps)
    out.sort(key=lambda m: (m.stamp, not isinstance(m, Odometry2D)))
    return out


def frontend_figures(drive: Drive) -> dict:
    fe = SweepFrontend()
    errs, odo, secs, nees, dist_med, dist_p90, flags = [], [], [], [], [], [], {}
    for i, msg in enumerate(drive.sweeps):
        r = fe.process(from_message(msg, max_range=fe.config.max_range), drive.odom_at)
        for f in r.flags:
            flags[f] = flags.get(f, 0) + 1
        T = drive.sweep_truth[i]
        c, s = np.cos(T[2]), np.sin(T[2])
        world = r.deskewed @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [T[0], T[1], 0]
        d = drive.scene.distance(world) if i < len(drive.sweeps) else None
        dist_med.append(np.median(d))
        dist_p90.append(np.percentile(d, 90))
        if r.factor is None:
            continue
        truth = between(drive.sweep_truth[i - 1], T)
        o = between(drive.odom_at(drive.sweeps[i - 1].stamp), drive.odom_at(msg.stamp)) - truth
        e = r.factor.delta - truth
        e[2], o[2] = wrap(e[2]), wrap(o[2])
        errs.append(e)
        odo.append(o)
        if r.match is not None:
            secs.append(r.match.seconds)
        nees.append(float(e @ np.linalg.solve(r.factor.covariance, e)))
    E, O, nees = np.array(errs), np.array(odo), np.array(nees)
    te, re = np.hypot(E[:, 0], E[:, 1]), np.degrees(np.abs(E[:, 2]))
    to, ro = np.hypot(O[:, 0], O[:, 1]), np.degrees(np.abs(O[:, 2]))
    return {"pairs": len(E), "trans_med": np.median(te), "trans_p90": np.percentile(te, 90),
            "rot_med": np.median(re), "rot_p90": np.percentile(re, 90),
            "odom_trans_med": np.median(to), "odom_rot_med": np.median(ro), "odom_rot_p90": np.percentile(ro, 90),
            "match_med": np.median(secs), "match_p90": np.percentile(secs, 90),
            "nees_mean": nees.mean(), "nees_in95": np.mean(nees < CHI2_95_3DOF),
            "dist_med": np.median(dist_med), "dist_p90": np.median(dist_p90), "flags": flags}


def ate(drive: Drive, stamps: np.ndarray, poses: np.ndarray) -> tuple[float, float, float]:
    """RMS and max position error (m) and RMS heading error (deg) at the trajectory's stamps."""
    truth = drive.truth_at(stamps)
    d = np.hypot(*(poses[:, :2] - truth[:, :2]).T)
    h = np.degrees(wrap(poses[:, 2] - truth[:, 2]))
    return float(np.sqrt(np.mean(d ** 2))), float(d.max()), float(np.sqrt(np.mean(h ** 2)))


def pipeline_figures(drive: Drive) -> dict:
    from pipelines.sweeps import SweepMapping

    pipe = SweepMapping("sim")
    t0 = time.perf_counter()
    ms = []
    for m in messages(drive):
        if isinstance(m, Odometry2D):
            pipe.add_odometry(m.stamp, (m.x, m.y, m.theta))
        else:
            ms.append(pipe.add_sweep(m.stamp, from_message(m, max_range=pipe.config.sweep.max_range)).processing_ms)
    wall = time.perf_counter() - t0
    stamps, poses = pipe.trajectory()
    return {"ate": ate(drive, stamps, poses), "odom_ate": ate(drive, stamps, drive.odom_at(stamps)),
            "wall": wall, "sweep_ms_med": np.median(ms), "sweep_ms_p90": np.percentile(ms, 90),
            "neighbours": pipe.loops_accepted, "neighbours_refused": pipe.loops_rejected}


def service_figures(drive: Drive) -> dict:
    from client.replay import replay_messages
    from service.server import ZenlocService
    from client.session import loopback_pair, open_session

    service_settings, robot_settings = loopback_pair()
    with ZenlocService(service_settings) as service, open_session(robot_settings) as session:
        res = replay_messages(session, "spinner", messages(drive), sensor="spin", window=2, timeout=120)
        status = service.robot_status("spinner")
    return {"ate": ate(drive, res.stamps, res.poses), "sent": res.scans_sent, "acked": res.scans_acked,
            "refused": res.scans_refused, "processed": status.scans_processed, "wall": res.wall_s,
            "data": res.data_s, "errors": res.errors_by_code(), "ms_med": float(np.median(res.processing_ms))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--passes", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-service", action="store_true", help="skip the run through zenoh")
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args()

    t = time.perf_counter()
    drive = make_drive(args.passes, args.seed)
    print(f"simulated {drive.duration:.0f} s of driving, {len(drive.sweeps)} sweeps, in {time.perf_counter() - t:.1f} s",
          file=sys.stderr)
    f = frontend_figures(drive)
    rows = [
        ("sweep-to-sweep error, median (target <= 2 cm, 0.5 deg)",
         f"{f['trans_med'] * 100:.2f} cm, {f['rot_med']:.3f} deg",
         f"odometry {f['odom_trans_med'] * 100:.2f} cm, {f['odom_rot_med']:.3f} deg"),
        ("sweep-to-sweep error, p90", f"{f['trans_p90'] * 100:.2f} cm, {f['rot_p90']:.3f} deg",
         f"odometry rotation p90 {f['odom_rot_p90']:.3f} deg"),
        ("deskewed points to true surfaces (target <= 3 cm)",
         f"median {f['dist_med'] * 100:.2f} cm, p90 {f['dist_p90'] * 100:.2f} cm", "per sweep, median over sweeps"),
        ("match time per sweep pair (target <= 0.14 s)", f"median {f['match_med']:.3f} s, p90 {f['match_p90']:.3f} s",
         "seed 1.2 s"),
        ("covariance NEES (3 = honest)", f"mean {f['nees_mean']:.2f}, {f['nees_in95'] * 100:.1f} % inside 95 %",
         f"flags {f['flags']}"),
    ]
    p = pipeline_figures(drive)
    rows.append(("ATE, pipeline offline (target <= 5 cm)",
                 f"RMS {p['ate'][0] * 100:.2f} cm, max {p['ate'][1] * 100:.2f} cm, heading {p['ate'][2]:.2f} deg",
                 f"odometry RMS {p['odom_ate'][0] * 100:.1f} cm; {p['sweep_ms_med']:.0f} ms per sweep median, "
                 f"{p['neighbours']} overlap factors ({p['neighbours_refused']} refused)"))
    if not args.no_service:
        s = service_figures(drive)
        rows.append(("ATE, through the service over zenoh",
                     f"RMS {s['ate'][0] * 100:.2f} cm, max {s['ate'][1] * 100:.2f} cm",
                     f"{s['processed']}/{s['sent']} sweeps processed, {s['refused']} refused, errors {s['errors']}; "
                     f"{s['wall']:.0f} s wall for {s['data']:.0f} s of data"))
    print_table(["measure", "zenloc", "note"], rows, args.markdown)


if __name__ == "__main__":
    main()
