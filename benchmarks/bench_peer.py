"""The peer, side by side: yag-slam 0.3.0 (PyPI; OpenKarto's correlative scan matcher in C++,
sparse pose adjustment by sba_cpp, the graph in Python) on the full shared logs, scored with
zenloc's relation error (evaluation/relations.py).

    .venv/bin/python benchmarks/bench_peer.py [--logs intel fr079] [--venv /work/peer-venv] [--json FILE]

yag-slam and its dependencies go into a venv of their own (``--venv``; made with
``python -m venv`` and pip when it is absent; ``--no-install`` only uses one that is there):
they pin nothing that zenloc's venv should take in. yag_slam.scan_matching imports cv2
without declaring it, so opencv-python-headless is installed beside it. When the peer cannot
be installed or imported, the benchmark says so and exits 0 with ``"skipped"`` in its JSON.

What runs, the way yag-slam's own ROS 1 node (ros1/slam_node_ros1) runs it: each scan at its
laser pose from odometry (CARMEN's FLASER x y theta); a keyframe gate of 0.5 m / 0.5 rad
(the node's min_distance / min_rotation: a scan is processed when the laser moved at least
that far or turned at least that much since the last one processed); the node's matcher
settings (sequential: 0.3 m search, 1 cm, smear 7 cm; loop: 4 m, 5 cm, smear 3 cm) and loop
gates (chains of 10, responses 0.6 coarse / 0.7 fine); GraphSlam.process_scan for each
keyframe, which matches against the last 10, searches loops and optimizes on a closure.

The relations need a pose for every scan: a scan between keyframes gets the last keyframe's
final (optimized) pose composed with the odometry since it, the usual keyframe SLAM output;
laser poses are taken back to the robot by the log's laser mount, as zenloc reports them.
The trajectory (TUM, the log's written stamps) goes to ``--out-dir``. Wall time is the loop
over the log's scans inside the peer's process (imports and reading the log excluded); CPU
time beside it (the machine is shared). Data duration / wall = x real time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = ROOT.parent / "shared" / "data" / "carmen"
LOGS = {"intel": "intel.clf.bz2", "fr079": "fr079.clf.bz2"}
RELATIONS = {"intel": "intel.relations", "fr079": "fr079.relations"}
PEER = "yag-slam==0.3.0"
PEER_EXTRA = ("opencv-python-headless",)  # imported by yag_slam.scan_matching, not in its requirements
DEFAULT_VENV = ROOT.parent / "peer-venv"

#: yag-slam's ROS 1 node defaults (ros1/slam_node_ros1, setup_mapper and __init__)
SEQ_MATCHER = {
    "angle_variance_penalty": 0.349, "distance_variance_penalty": 0.3, "coarse_search_angle_offset": 0.349,
    "coarse_angle_resolution": 0.0349, "fine_search_angle_resolution": 0.00349, "use_response_expansion": True,
    "range_threshold": 20, "minimum_angle_penalty": 0.9, "search_size": 0.3, "resolution": 0.01,
    "smear_deviation": 0.07,
}
LOOP_MATCHER = {**SEQ_MATCHER, "search_size": 4.0, "resolution": 0.05, "smear_deviation": 0.03}
GRAPH = {"loop_search_min_chain_size": 10, "scan_buffer_len": 10, "min_response_coarse": 0.6,
         "min_response_fine": 0.7}


# --------------------------------------------------------------------------- inside the peer's venv


def _loop(mapper, ranges, laser, a_min, a_max, a_inc, r_max, config, keyframes: list) -> None:
    """The node's keyframe gate, then GraphSlam.process_scan for each keyframe."""
    from yag_slam.models import LocalizedRangeScan

    min_d2, min_rot = config["min_distance"] ** 2, config["min_rotation"]
    last = None
    for i in range(len(ranges)):
        x, y, th = laser[i]
        if last is not None:
            dyaw = abs((th - last[2] + np.pi) % (2 * np.pi) - np.pi)
            if (x - last[0]) ** 2 + (y - last[1]) ** 2 < min_d2 and dyaw < min_rot:
                continue
        last = (x, y, th)
        scan = LocalizedRangeScan(ranges[i].tolist(), a_min, a_max, a_inc, 0.0, r_max,
                                  config["seq"]["range_threshold"], float(x), float(y), float(th))
        _, closed = mapper.process_scan(scan)
        mapper.closures += bool(closed)
        keyframes.append(i)


def peer_main(scans_npz: Path, out_npz: Path, config: dict) -> None:
    """Run yag-slam on the scans (this runs under the peer venv's python: numpy and yag-slam only)."""
    from yag_slam.graph_slam import GraphSlam
    from yag_slam.scan_matching import Scan2DMatcherCpp

    d = np.load(scans_npz)
    ranges, laser = d["ranges"], d["laser"]
    a_min, a_inc, r_max = float(d["angle_min"]), float(d["angle_increment"]), float(d["range_max"])
    a_max = a_min + (ranges.shape[1] - 1) * a_inc
    seq = Scan2DMatcherCpp(config_dict=config["seq"])
    loop = Scan2DMatcherCpp(config["loop"], loop=True)
    g = config["graph"]
    # verbose: GraphSlam.try_to_close_loop applies its fine-response gate only when verbose is
    # on (``if res.response < self.min_response_fine and self.verbose: continue``)
    mapper = GraphSlam(seq, loop, loop_search_min_chain_size=g["loop_search_min_chain_size"],
                       scan_buffer_len=g["scan_buffer_len"], min_response_coarse=g["min_response_coarse"],
                       min_response_fine=g["min_response_fine"], verbose=g.get("verbose", False))
    mapper.closures = 0
    keyframes: list[int] = []
    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):  # verbose prints per keyframe
        cpu0, t0 = time.process_time(), time.perf_counter()
        _loop(mapper, ranges, laser, a_min, a_max, a_inc, r_max, config, keyframes)
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    poses = np.array([[v.obj.corrected_pose.x, v.obj.corrected_pose.y, v.obj.corrected_pose.euler[-1]]
                      for v in mapper.graph.vertices])
    np.savez(out_npz, keyframes=np.array(keyframes), poses=poses, wall=wall, cpu=cpu, closures=mapper.closures,
             edges=len(mapper.graph.edges))


# --------------------------------------------------------------------------- the venv


def ensure_venv(venv: Path, install: bool) -> tuple[Path | None, str]:
    """(the peer's python, "") when yag-slam imports there, else (None, why)."""
    py = venv / "bin" / "python"
    check = [str(py), "-c", "import yag_slam.graph_slam, yag_slam.scan_matching, yag_slam.models"]
    if py.exists() and subprocess.run(check, capture_output=True, timeout=300).returncode == 0:
        return py, ""
    if not install:
        return None, f"yag-slam does not import in {venv} (and --no-install)"
    try:
        if not py.exists():
            subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True, timeout=300)
        r = subprocess.run([str(py), "-m", "pip", "install", "-q", PEER, *PEER_EXTRA], capture_output=True,
                           text=True, timeout=1800)
        if r.returncode != 0:
            return None, f"pip install {PEER} failed: {(r.stderr or r.stdout).strip().splitlines()[-1:]}"
    except (subprocess.SubprocessError, OSError) as exc:
        return None, f"cannot make the peer's venv {venv}: {exc}"
    r = subprocess.run(check, capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        return None, f"yag-slam installed in {venv} but does not import: {r.stderr.strip().splitlines()[-1:]}"
    return py, ""


def _version(py: Path) -> str:
    r = subprocess.run([str(py), "-m", "pip", "show", "yag-slam"], capture_output=True, text=True, timeout=120)
    return next((ln.split()[1] for ln in r.stdout.splitlines() if ln.startswith("Version:")), "?")


# --------------------------------------------------------------------------- one log


def run_log(py: Path, name: str, out_dir: Path, config: dict) -> dict:
    from evaluation.relations import load_relations, relation_error
    from formats.carmen import read_carmen
    from formats.trajectories import write_tum
    from proto.se2 import between, compose, inverse

    log = read_carmen(DATA / LOGS[name])
    scans = log.scans
    geometry = {(s.angle_min, s.angle_increment, s.range_max, len(s.ranges)) for s in scans}
    if len(geometry) != 1:
        raise ValueError(f"{name}: scans of {len(geometry)} geometries; one expected")
    a_min, a_inc, r_max, _ = geometry.pop()
    laser = np.array([s.laser for s in scans], float)
    with tempfile.TemporaryDirectory(prefix="bench-peer-") as tmp:
        inp, out = Path(tmp) / "scans.npz", Path(tmp) / "out.npz"
        np.savez(inp, ranges=np.array([s.ranges for s in scans], np.float64), laser=laser, angle_min=a_min,
                 angle_increment=a_inc, range_max=r_max)
        (Path(tmp) / "config.json").write_text(json.dumps(config))
        t = time.perf_counter()
        r = subprocess.run([str(py), __file__, "--peer", str(inp), str(out), str(Path(tmp) / "config.json")],
                           capture_output=True, text=True)
        process_wall = time.perf_counter() - t
        if r.returncode != 0:
            raise RuntimeError(f"yag-slam failed on {name}:\n{r.stderr[-3000:]}")
        res = np.load(out)
        kf, kf_laser_opt = res["keyframes"], res["poses"]
        wall, cpu = float(res["wall"]), float(res["cpu"])
        closures, edges = int(res["closures"]), int(res["edges"])
    # every scan: the last keyframe's optimized pose, then odometry since it; laser -> robot
    last_kf = kf[np.searchsorted(kf, np.arange(len(scans)), side="right") - 1]
    pos = np.searchsorted(kf, last_kf)
    laser_est = compose(kf_laser_opt[pos], between(laser[last_kf], laser))
    mount = np.array([s.mount for s in scans], float)
    robot_est = compose(laser_est, inverse(mount))
    stamps = np.array([s.stamp_written for s in scans])
    out_dir.mkdir(parents=True, exist_ok=True)
    traj_path = out_dir / f"yag-slam-{name}.tum"
    write_tum(traj_path, stamps, robot_est)
    e = relation_error(stamps, robot_est, load_relations(DATA / RELATIONS[name]))
    return {"log": name, "scans": len(scans), "keyframes": int(len(kf)), "loop_closures": closures,
            "edges": edges, "data_s": log.duration, "wall_s": wall, "cpu_s": cpu, "process_wall_s": process_wall,
            "x_real_time": log.duration / wall, "trans_mean": e.trans_mean, "trans_std": e.trans_std,
            "rot_mean_deg": e.rot_mean_deg, "rot_std_deg": e.rot_std_deg, "relations": e.count,
            "trajectory": str(traj_path)}


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--peer":
        peer_main(Path(sys.argv[2]), Path(sys.argv[3]), json.loads(Path(sys.argv[4]).read_text()))
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--logs", nargs="+", choices=sorted(LOGS), default=["intel", "fr079"])
    ap.add_argument("--venv", type=Path, default=DEFAULT_VENV, help="the peer's own venv (made if absent)")
    ap.add_argument("--no-install", action="store_true", help="use --venv as it is; never pip install")
    ap.add_argument("--min-distance", type=float, default=0.5, help="keyframe gate, m")
    ap.add_argument("--min-rotation", type=float, default=0.5, help="keyframe gate, rad")
    ap.add_argument("--fine-gate", action="store_true", help="apply yag-slam's fine loop-response gate (0.7), "
                    "which its code only checks with verbose=True; off by default, as the package runs")
    ap.add_argument("--out-dir", type=Path, default=Path(tempfile.gettempdir()) / "bench-peer",
                    help="where the TUM trajectories go")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    py, why = ensure_venv(args.venv, not args.no_install)
    meta = {"peer": PEER, "venv": str(args.venv), "date": date.today().isoformat(), "cores": os.cpu_count(),
            "loadavg_before": os.getloadavg()}
    if py is None:
        print(f"bench_peer: skipped: {why}")
        if args.json:
            args.json.write_text(json.dumps({**meta, "skipped": why}, indent=1))
        return
    config = {"seq": SEQ_MATCHER, "loop": LOOP_MATCHER, "graph": GRAPH | {"verbose": args.fine_gate},
              "min_distance": args.min_distance,
              "min_rotation": args.min_rotation}
    meta |= {"version": _version(py), "config": config}
    results = []
    for name in args.logs:
        r = run_log(py, name, args.out_dir, config)
        results.append(r)
        print(f"yag-slam {meta['version']} on {name}: {r['trans_mean']:.4f} ± {r['trans_std']:.4f} m, "
              f"{r['rot_mean_deg']:.3f} ± {r['rot_std_deg']:.3f} deg ({r['relations']} relations); "
              f"{r['keyframes']} keyframes of {r['scans']} scans, {r['loop_closures']} loop closures; "
              f"{r['wall_s']:.1f} s wall ({r['cpu_s']:.1f} s CPU) for {r['data_s']:.0f} s of data = "
              f"{r['x_real_time']:.0f}x real time; trajectory {r['trajectory']}", flush=True)
    meta["loadavg_after"] = os.getloadavg()
    if args.json:
        args.json.write_text(json.dumps({**meta, "logs": results}, indent=1))


if __name__ == "__main__":
    main()
