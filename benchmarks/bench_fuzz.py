"""Fuzz benchmark (issue 7): 10,000 malformed messages and queries on every key the service
listens on, while a valid robot replays the Intel log's first 400 s over zenoh on loopback.

    .venv/bin/python benchmarks/bench_fuzz.py [--cases 10000] [--seed 0] [--seconds 400] [--markdown]

Two clean replays first (the pipeline must be deterministic: the fuzzed trajectory is compared
with a clean one), then the fuzzed replay. Prints, per category and per key: cases sent, answered
with the expected code, with another, unanswered, accepted (must be 0); crashes (service restarts,
worker deaths); whether the valid robot took all of its own messages; its trajectory against the
clean one and its relation error (Kümmerle et al.) against intel.relations. Exit status 1 when a
check fails.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from report import print_table  # noqa: E402

from formats.carmen import read_carmen  # noqa: E402
from service.cli import relations_within  # noqa: E402
from evaluation.relations import load_relations, relation_error  # noqa: E402
from tests.fuzz import (Context, expected_errors_by_code, generate, run_replay, tally,  # noqa: E402
                        trajectory_difference)

DATA = ROOT.parent / "shared" / "data" / "carmen"
ROBOT = "intel"
COLUMNS = ("sent", "expected", "other", "unanswered", "accepted")


def _rows(groups: dict[str, Counter]) -> list[tuple]:
    return [(name, *(f"{row[c]:,}" for c in COLUMNS)) for name, row in groups.items()]


def _error(run, relations):
    stamps, poses = run.replay.stamps, run.trajectory.poses
    return relation_error(stamps, poses, relations_within(relations, stamps))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seconds", type=float, default=400.0, help="replay the Intel log's first N s")
    ap.add_argument("--markdown", action="store_true")
    ap.add_argument("--verbose", action="store_true", help="the service's log lines (one per refusal kind)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.ERROR)

    log = read_carmen(DATA / "intel.clf.bz2", max_seconds=args.seconds)
    relations = load_relations(DATA / "intel.relations")
    print(f"Intel, first {args.seconds:g} s: {len(log.scans):,} scans, {len(log.odometry):,} odometry", file=sys.stderr)
    clean = [run_replay(log, ROBOT) for _ in range(2)]
    for c in clean:
        print(f"clean replay: {c.wall_s:.1f} s, {len(c.trajectory or [])} rows", file=sys.stderr)
    repeat = trajectory_difference(clean[0].trajectory, clean[1].trajectory)

    t0 = time.perf_counter()
    sent = [0]

    def progress(i: int) -> None:
        sent[0] = i + 1
        if sent[0] % 1000 == 0:
            print(f"  {sent[0]:,} cases sent ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)

    run = run_replay(log, ROBOT, generate(args.seed, Context.of(log, ROBOT, args.cases)), args.cases, on_case=progress)
    against_clean = trajectory_difference(clean[0].trajectory, run.trajectory) if run.trajectory else None

    print_table(("category",) + COLUMNS, _rows(tally(run.verdicts, lambda c: c.category)), args.markdown)
    print()
    print_table(("key (whose)",) + COLUMNS, _rows(tally(run.verdicts, lambda c: f"{c.label} ({c.target})")),
                args.markdown)
    print()
    totals = tally(run.verdicts, lambda c: "all")["all"]
    refused = run.valid_refused()
    robot_counts_ok = run.robot_status is not None and \
        run.robot_status.errors_by_code == expected_errors_by_code(run.verdicts, ROBOT)
    unattributed_ok = run.status is not None and run.status.unattributed_errors == Counter(
        v.case.code for v in run.verdicts if not v.case.query and v.case.target != "valid")
    err_clean, err_fuzz = _error(clean[0], relations), (_error(run, relations) if run.trajectory else None)
    summary = [
        ("cases (seed)", f"{len(run.verdicts):,} ({args.seed}) in {run.wall_s:.0f} s, replay of "
                         f"{len(log.scans):,} scans alongside"),
        ("answered as expected", f"{totals['expected']:,} / {totals['sent']:,}"),
        ("other code / unanswered / accepted", f"{totals['other']} / {totals['unanswered']} / {totals['accepted']}"),
        ("crashes (restarts, worker deaths)", f"{run.crashes}"),
        ("service answering at the end", "yes" if run.alive else f"NO ({run.replay_error})"),
        ("valid messages refused", "none" if not refused else "; ".join(refused)),
        ("valid robot's errors_by_code = its bad cases", "yes" if robot_counts_ok else "NO"),
        ("unattributed refusals in zenloc/status = ghost + bad-name cases", "yes" if unattributed_ok else "NO"),
        ("robots created from bad keys", ", ".join(run.ghosts_created) or "none"),
        ("two clean replays differ by", f"{repeat[0] * 1e3:.3f} mm, {repeat[1]:.2e} rad"),
        ("fuzzed vs clean trajectory", "-" if against_clean is None else
         f"{against_clean[0] * 1e3:.3f} mm, {against_clean[1]:.2e} rad (max over {len(run.trajectory):,} rows)"),
        ("relation error, clean", err_clean.row()),
        ("relation error, fuzzed", "-" if err_fuzz is None else err_fuzz.row()),
    ]
    print_table(("check", "result"), summary, args.markdown, width=60)
    ok = (totals["expected"] == totals["sent"] and totals["accepted"] == 0 and run.crashes == 0 and run.alive
          and not refused and robot_counts_ok and unattributed_ok and not run.ghosts_created
          and against_clean is not None and against_clean[0] < 1e-3 and against_clean[1] < 1e-3)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
