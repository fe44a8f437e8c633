"""A whole CARMEN log against the same log as a ROS 2 bag: `zenloc convert`, then `zenloc run`
on each, then the two trajectories compared row by row (the bag holds the reader's repaired
stamps, so rows are matched by order and scored on the log's stamps).

    .venv/bin/python benchmarks/bench_rosbag.py [--log intel] [--seconds N]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data" / "carmen"

from evaluation.relations import load_relations, relation_error  # noqa: E402
from formats.trajectories import read_tum  # noqa: E402


def _zenloc(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "service", *args], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--log", default="intel", choices=["intel", "fr079"])
    ap.add_argument("--seconds", type=float, default=None, help="only the log's first N s")
    args = ap.parse_args()
    log = DATA / f"{args.log}.clf.bz2"
    cut = ["--seconds", str(args.seconds)] if args.seconds else []
    with tempfile.TemporaryDirectory() as tmp:
        bag, a, b = Path(tmp) / "bag", Path(tmp) / "log.tum", Path(tmp) / "bag.tum"
        _zenloc("convert", str(log), str(bag), *cut)
        _zenloc("run", str(log), "--no-progress", "--trajectory-out", str(a), *cut)
        _zenloc("run", str(bag), "--no-progress", "--trajectory-out", str(b), *cut)
        ta, pa = read_tum(a)
        tb, pb = read_tum(b)
    assert len(ta) == len(tb), (len(ta), len(tb))
    d = np.hypot(*(pa[:, :2] - pb[:, :2]).T)
    dth = np.abs(np.angle(np.exp(1j * (pa[:, 2] - pb[:, 2]))))
    print(f"{args.log}{f' first {args.seconds:g} s' if args.seconds else ''}: {len(ta)} scans; bag vs log "
          f"position difference median {np.median(d) * 1e3:.4f} mm, max {d.max() * 1e3:.4f} mm; heading max "
          f"{np.degrees(dth.max()):.5f} deg")
    rel = load_relations(DATA / f"{args.log}.relations")
    rel = rel[(rel[:, 0] >= ta[0]) & (rel[:, 1] <= ta[-1])]
    for name, poses in (("log", pa), ("bag", pb)):
        print(f"  {name}: {relation_error(ta, poses, rel).row()}")


if __name__ == "__main__":
    main()
