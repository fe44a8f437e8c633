"""Micro-benchmark of proto.wire on a 1,081-beam LaserScan2D (median of 2,000 runs).

Run from the repo root: .venv/bin/python benchmarks/bench_wire.py
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from proto import LaserScan2D, decode, encode  # noqa: E402

RUNS = 2000
BEAMS = 1081


def median_us(fn, runs: int = RUNS) -> float:
    for _ in range(50):  # warm caches and pydantic's lazy paths
        fn()
    samples = []
    for _ in range(runs):
        t0 = time.perf_counter_ns()
        fn()
        samples.append(time.perf_counter_ns() - t0)
    return statistics.median(samples) / 1e3


def main() -> None:
    rng = np.random.default_rng(0)
    scan = LaserScan2D(
        stamp=976052883.08,
        seq=42,
        angle_min=-3 * np.pi / 4,
        angle_increment=np.deg2rad(0.25),
        range_min=0.02,
        range_max=30.0,
        ranges=rng.uniform(0.1, 30.0, BEAMS).astype(np.float32),
    )
    data = encode(scan)
    assert decode(data, LaserScan2D) == scan
    print(f"LaserScan2D, {BEAMS} beams, {len(data)} bytes on the wire, median of {RUNS} runs")
    print(f"  encode                 {median_us(lambda: encode(scan)):8.1f} us")
    print(f"  decode                 {median_us(lambda: decode(data)):8.1f} us")
    print(f"  decode(expected=...)   {median_us(lambda: decode(data, LaserScan2D)):8.1f} us")
    print(f"  construct from ndarray {median_us(lambda: LaserScan2D(**{**dict(scan), 'ranges': scan.ranges})):8.1f} us")


if __name__ == "__main__":
    main()
