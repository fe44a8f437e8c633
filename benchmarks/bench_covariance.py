"""Are the matchers' covariances honest on a log they were not calibrated on?

    .venv/bin/python benchmarks/bench_covariance.py [--logs intel fr079] [--matchers icp cox ...]
        [--seconds N] [--model roughness|residual] [--calibrate LOG] [--no-sim] [--markdown]

Real data: the ground-truth relations less than 20 s apart (evaluation/pairs.py), each
pair matched scan to scan from its odometry guess. For every matcher its one covariance
scale (MatchNoise.effective_points) is fitted on each log in turn (95 % of its errors
inside its 95 % ellipsoid there: evaluation/pairs.py ``calibrate``) and the fit is evaluated on every log: in sample on the log it was fitted
on, out of sample on the other. The matcher's defaults are evaluated too. Reported: the
NEES mean (3 = honest), the shares inside the 95 % / 99 % chi-square ellipsoids (0.95 /
0.99 = honest), the median errors. The model fitted is each matcher's own, except ICP's:
the roughness model (ROUGHNESS_NOISE: the frontend's default; ICPConfig's default stays the residual model for the
loop closer), or --model for all. ``combined`` is not fitted on its own: it uses the cox
and idc fits of the same log.

Simulation (tests/sim2d.py): the AMOS room with independent Gaussian range noise of a
known sigma, for three lasers (180 beams at 1 deg, 720 at 0.5 deg, a short-range 682-beam
240-deg one), every matcher with the simulator's noise model (IDEAL_SENSOR: independent
residuals, no systematic error): its NEES must be 3 there too; beside it the real-laser
model (what is fitted above), whose NEES is far below 3 there (the simulator has none of
the errors it adds) and whose sigma should not shrink with the beam count.

``--calibrate LOG`` prints only the fitted effective_points per matcher on LOG (what the
defaults in the matchers' configs come from).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evaluation.pairs import calibrate, evaluate_matcher, nees_summary, relation_pairs  # noqa: E402
from evaluation.relations import load_relations  # noqa: E402
from formats.carmen import read_carmen  # noqa: E402
from frontends.icp2d import ROUGHNESS_NOISE  # noqa: E402
from frontends.laser2d import MATCHERS, Laser2DConfig, ideal_sensor, make_matcher  # noqa: E402
from proto.se2 import compose, tangent_error  # noqa: E402
from tests.sim2d import AMOS_REFERENCE, AMOS_TRUTH, box_room, scan_points  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "carmen"
FITTED = ("icp", "cox", "ccf", "idc")     # matchers with their own noise model


# The noise model fitted per matcher unless --model says otherwise: each one's default, but ICP's
# roughness model (ICPConfig's default is the residual model, for the loop closer: frontends/icp2d.py).
FIT_NOISE = {"icp": ROUGHNESS_NOISE}


def config_with(name: str, points: dict[str, float], model: str | None, defaults: bool = False) -> Laser2DConfig:
    """Laser2DConfig for matcher ``name`` with effective_points per noise model (and the model);
    ``defaults``: the configs as they are."""
    cfg = Laser2DConfig(matcher=name)
    if defaults and model is None:
        return cfg
    update = {}
    for part in FITTED:
        noise = getattr(cfg, part).noise if defaults else FIT_NOISE.get(part, getattr(cfg, part).noise)
        changes = {}
        if part in points:
            changes["effective_points"] = points[part]
        if model is not None:
            changes["model"] = model
        update[part] = getattr(cfg, part).model_copy(update={"noise": noise.model_copy(update=changes)})
    return cfg.model_copy(update=update)


def load_pairs(log: str, seconds: float | None):
    data = read_carmen(DATA / f"{log}.clf.bz2", max_seconds=seconds)
    return relation_pairs(data, load_relations(DATA / f"{log}.relations"))


def fit(name: str, pairs, model: str | None) -> float:
    start = FIT_NOISE.get(name, getattr(Laser2DConfig(), name).noise).effective_points or 4.0
    n, _ = calibrate(lambda n: make_matcher(name, config_with(name, {name: n}, model)), pairs, start)
    return n


def real_rows(logs, matchers, seconds, model):
    pairs = {log: load_pairs(log, seconds) for log in logs}
    fitted = {log: {} for log in logs}
    for log in logs:
        for name in FITTED:
            if name in matchers or ("combined" in matchers and name in ("cox", "idc")):
                fitted[log][name] = fit(name, pairs[log], model)
                print(f"  fitted {name} on {log}: effective_points {fitted[log][name]:.3g}", file=sys.stderr, flush=True)
    rows = []
    for name in matchers:
        for log in logs:
            cfg = config_with(name, {}, model, defaults=True)
            s = nees_summary(evaluate_matcher(make_matcher(name, cfg), pairs[log]))
            rows.append((name, "defaults", log, "-", _points(name, cfg), s))
        for cal in logs:
            points = fitted[cal]
            for log in logs:
                cfg = config_with(name, points, model)
                s = nees_summary(evaluate_matcher(make_matcher(name, cfg), pairs[log]))
                rows.append((name, cal, log, "in" if log == cal else "OUT", _points(name, cfg), s))
    return rows


def _points(name: str, cfg: Laser2DConfig) -> str:
    if name == "combined":
        return f"cox {cfg.cox.noise.effective_points:.3g} {cfg.cox.noise.model}, " \
               f"idc {cfg.idc.noise.effective_points:.3g} {cfg.idc.noise.model}"
    noise = getattr(cfg, name).noise
    return f"{noise.effective_points:.3g} {noise.model}"


# Simulated lasers in the AMOS room: (label, beam angles, max range, range sigma).
SIM_LASERS = (
    ("180 beams, 1 deg, 10 mm", np.radians(-90.0) + np.radians(1.0) * np.arange(180), 30.0, 0.010),
    ("720 beams, 0.5 deg, 25 mm (AMOS)", -np.pi + np.radians(0.5) * np.arange(720), 30.0, 0.025),
    ("682 beams, 240 deg, 5.6 m, 10 mm", np.radians(-120.0) + np.radians(240.0 / 681) * np.arange(682), 5.6, 0.010),
)


def sim_rows(matchers, n_pairs: int, seed: int = 0):
    walls = box_room(10.0, 10.0)
    cur = compose(AMOS_REFERENCE, AMOS_TRUTH)
    rows = []
    for label, angles, max_range, sigma in SIM_LASERS:
        rng = np.random.default_rng(seed)
        pairs = [(scan_points(walls, AMOS_REFERENCE, angles, max_range, sigma, rng),
                  scan_points(walls, cur, angles, max_range, sigma, rng)) for _ in range(n_pairs)]
        for name in matchers:
            for noise_label, cfg in (("ideal sensor", ideal_sensor(Laser2DConfig(matcher=name))),
                                     ("real laser", config_with(name, {}, None))):
                matcher = make_matcher(name, cfg)
                nees, err, sx = [], [], []
                for a, b in pairs:
                    m = matcher.match(matcher.build_reference([(np.zeros(3), matcher.describe(a))]), b, np.zeros(3))
                    if not m.usable(0.25):
                        continue
                    e = tangent_error(m.pose, AMOS_TRUTH)
                    nees.append(float(e @ np.linalg.solve(m.covariance, e)))
                    err.append(e)
                    sx.append(np.sqrt(m.covariance[0, 0]))
                nees, err = np.array(nees), np.array(err).reshape(-1, 3)
                rows.append((label, name, noise_label, len(nees), n_pairs, nees.mean() if len(nees) else np.nan,
                             np.mean(nees <= 7.815) if len(nees) else np.nan, np.mean(nees <= 11.345) if len(nees) else np.nan,
                             1e3 * err[:, 0].std() if len(err) else np.nan, 1e3 * np.median(sx) if sx else np.nan))
    return rows


def show(header, rows, markdown: bool) -> None:
    if markdown:
        print("| " + " | ".join(header) + " |")
        print("|" + "---|" * len(header))
        for r in rows:
            print("| " + " | ".join(r) + " |")
    else:
        widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
        print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
        for r in rows:
            print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--logs", nargs="*", default=["intel", "fr079"])
    ap.add_argument("--matchers", nargs="*", default=list(MATCHERS))
    ap.add_argument("--seconds", type=float, default=None, help="only the first N s of each log (default: all)")
    ap.add_argument("--model", choices=["roughness", "residual"], default=None,
                    help="the noise model of every matcher (default: each matcher's own)")
    ap.add_argument("--calibrate", metavar="LOG", default=None, help="only fit effective_points on LOG and print them")
    ap.add_argument("--sim-pairs", type=int, default=100)
    ap.add_argument("--no-sim", action="store_true")
    ap.add_argument("--markdown", action="store_true", help="markdown tables")
    args = ap.parse_args()
    if args.calibrate:
        pairs = load_pairs(args.calibrate, args.seconds)
        for name in [m for m in args.matchers if m in FITTED]:
            print(f"{name}: effective_points {fit(name, pairs, args.model):.3g} (fitted on {args.calibrate}, "
                  f"{len(pairs)} pairs)")
        return
    rows = real_rows(args.logs, args.matchers, args.seconds, args.model)
    span = "all" if args.seconds is None else f"first {args.seconds:.0f} s"
    print(f"Relation pairs ({span} of each log), noise model: {args.model or 'each matcher default'}\n")
    show(["matcher", "fitted on", "log", "sample", "effective_points", "used / pairs", "NEES mean", "NEES median",
          "inside 95 %", "inside 99 %", "median err (m / deg)"],
         [(name, cal, log, sample, pts, f"{s.accepted} / {s.total}", f"{s.mean:.2f}", f"{s.median:.2f}",
           f"{s.inside95:.3f}", f"{s.inside99:.3f}", f"{s.trans_median:.4f} / {s.rot_median_deg:.3f}")
          for name, cal, log, sample, pts, s in rows], args.markdown)
    if not args.no_sim:
        print(f"Simulation: AMOS room, {args.sim_pairs} pairs per laser, truth (282 mm, 282 mm, 4 deg) from the identity\n")
        show(["laser", "matcher", "noise model", "used / pairs", "NEES mean", "inside 95 %", "inside 99 %",
              "error sd x (mm)", "median sigma x (mm)"],
             [(lab, name, nl, f"{u} / {t}", f"{m:.2f}", f"{i95:.3f}", f"{i99:.3f}", f"{sd:.2f}", f"{sx:.2f}")
              for lab, name, nl, u, t, m, i95, i99, sd, sx in sim_rows(args.matchers, args.sim_pairs)], args.markdown)


if __name__ == "__main__":
    main()
