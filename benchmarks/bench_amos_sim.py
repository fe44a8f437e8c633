"""The AMOS paper's simulated experiments (its section 4.1, figures 8 and 9), per matcher.

    .venv/bin/python benchmarks/bench_amos_sim.py [--pairs 1000] [--png docs/corridor_covariance.png]

Room (figure 8): a 10 m x 10 m room of four walls, a 360-deg laser at 0.5 deg with
25 mm range noise, the reference scan near a corner and the current scan displaced
by (282 mm, 282 mm, 4.0 deg); every matcher starts from the identity. Reported:
mean and standard deviation of the estimate over the noisy pairs, beside the paper,
and the NEES of each match's own covariance (3 for an honest one).

Corridor (figure 9): two scans 0.5 m apart in a 2 m wide hallway whose ends lie
beyond the laser's 30 m range. The error ellipse of
each matcher's covariance beside the scatter of its estimates: the uncertainty
must lie along the corridor. Written as a PNG.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from frontends.laser2d import MATCHERS, Laser2DConfig, ideal_sensor, make_matcher  # noqa: E402
from proto.se2 import compose, tangent_error  # noqa: E402
from tests.sim2d import AMOS_TRUTH, amos_pair, corridor, scan_points  # noqa: E402

# Figure 8 of the paper: mean (mm, mm, deg) and sigma (mm, mm, deg); ccf's sigma of 0
# is its discretization, as the paper says.
PAPER = {
    "cox": ((283, 281, 4.0), (2.8, 3.0, 0.03)),
    "ccf": ((280, 280, 4.0), (0.0, 0.0, 0.00)),
    "idc": ((274, 283, 4.0), (3.6, 3.1, 0.04)),
}


def run_pairs(matcher, pairs, truth, guess=np.zeros(3)):
    est, nees, ms, degenerate, covs = [], [], [], 0, []
    for ref_pts, cur_pts in pairs:
        reference = matcher.build_reference([(np.zeros(3), matcher.describe(ref_pts))])
        t0 = time.perf_counter()
        m = matcher.match(reference, cur_pts, guess)
        ms.append((time.perf_counter() - t0) * 1e3)
        est.append(m.pose)
        covs.append(m.covariance)
        degenerate += m.degenerate
        e = tangent_error(m.pose, truth)
        nees.append(float(e @ np.linalg.solve(m.covariance, e)))
    return np.array(est), np.array(nees), np.array(ms), degenerate, np.array(covs)


def room(names, n_pairs, seed):
    rng = np.random.default_rng(seed)
    pairs = [amos_pair(rng) for _ in range(n_pairs)]
    rows = []
    for name in names:
        # The simulated laser is ideal, and the matcher is told so; the defaults are
        # calibrated for real lasers (their NEES here is reported beside).
        matcher = make_matcher(name, ideal_sensor(Laser2DConfig(matcher=name)))
        est, nees, ms, degenerate, _ = run_pairs(matcher, pairs, AMOS_TRUTH)
        _, nees_real, _, _, _ = run_pairs(make_matcher(name, Laser2DConfig(matcher=name)), pairs[:100], AMOS_TRUTH)
        mean = est.mean(axis=0)
        std = est.std(axis=0, ddof=1)
        rows.append(dict(name=name, mean=(mean[0] * 1e3, mean[1] * 1e3, np.degrees(mean[2])),
                         std=(std[0] * 1e3, std[1] * 1e3, np.degrees(std[2])),
                         nees_mean=float(nees.mean()), nees_median=float(np.median(nees)),
                         nees_real=float(nees_real.mean()),
                         ms_median=float(np.median(ms)), degenerate=degenerate))
    return rows


def verdict(row) -> str:
    truth = (AMOS_TRUTH[0] * 1e3, AMOS_TRUTH[1] * 1e3, np.degrees(AMOS_TRUTH[2]))
    mean_ok = all(abs(m - t) <= tol for m, t, tol in zip(row["mean"], truth, (2.0, 2.0, 0.02)))
    paper = PAPER.get(row["name"])
    std_ok = paper is None or all(s <= p + 1e-9 for s, p in zip(row["std"], paper[1]))
    nees_ok = 1.5 <= row["nees_mean"] <= 6.0
    return ", ".join([f"mean {'met' if mean_ok else 'NOT met'}",
                      "sigma " + ("-" if paper is None else "met" if std_ok else "NOT met"),
                      f"NEES {'met' if nees_ok else 'NOT met'}"])


def corridor_experiment(names, n_pairs, seed, png: Path | None):
    """Figure 9: each matcher's covariance ellipse and the scatter of its estimates."""
    rng = np.random.default_rng(seed)
    walls = corridor(200.0, 2.0)  # its ends out of the laser's reach
    angles = -np.pi + np.radians(0.5) * np.arange(720)
    ref_pose = np.array([0.0, 1.0, 0.0])
    truth = np.array([0.5, 0.05, np.radians(2.0)])
    cur_pose = compose(ref_pose, truth)
    pairs = [(scan_points(walls, ref_pose, angles, 30.0, 0.025, rng),
              scan_points(walls, cur_pose, angles, 30.0, 0.025, rng)) for _ in range(n_pairs)]
    out = []
    for name in names:
        matcher = make_matcher(name, ideal_sensor(Laser2DConfig(matcher=name)))
        # Start from the odometry-like guess 0.2 m short along the corridor.
        guess = truth + np.array([-0.2, 0.0, 0.0])
        est, nees, _, degenerate, covs = run_pairs(matcher, pairs, truth, guess)
        lam, vec = np.linalg.eigh(covs.mean(axis=0)[:2, :2])
        along = abs(vec[0, 1])  # |x component| of the major axis: 1 = along the corridor
        inside = float(np.mean([tangent_error(e, truth)[:2] @ np.linalg.solve(c[:2, :2], tangent_error(e, truth)[:2])
                                <= 5.99 for e, c in zip(est, covs)]))  # chi2(2) 95 %
        out.append(dict(name=name, est=est, covs=covs, along=along, inside95=inside, sigma_major=float(np.sqrt(lam[1])),
                        sigma_minor=float(np.sqrt(lam[0])), degenerate=degenerate, n=len(pairs)))
    if png is not None:
        plot_corridor(out, truth, png)
    return out


def plot_corridor(rows, truth, png: Path) -> None:
    """Per matcher: the errors of its estimates, and the 2-sigma ellipse of its mean
    covariance drawn around their mean. Honest when the truth (+) lies inside."""
    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, axes = plt.subplots(1, len(rows), figsize=(3.3 * len(rows), 3.6), squeeze=False)
    t = np.linspace(0, 2 * np.pi, 200)
    for ax, r in zip(axes[0], rows):
        err = (r["est"][:, :2] - truth[:2]) * 100                       # cm, corridor along x
        cov = np.mean(r["covs"], axis=0)[:2, :2] * 1e4                   # cm^2 (heading ~0: frames agree)
        lam, vec = np.linalg.eigh(cov)
        ell = vec @ np.diag(2 * np.sqrt(np.maximum(lam, 0))) @ np.vstack([np.cos(t), np.sin(t)])
        centre = err.mean(axis=0)
        ax.plot(err[:, 0], err[:, 1], ".", ms=2, color="0.55", label="estimate errors")
        ax.plot(centre[0] + ell[0], centre[1] + ell[1], "r-", lw=1.2, label="2-sigma of its covariance")
        ax.plot(0, 0, "k+", ms=10, mew=1.5, label="truth")
        span = max(np.abs(ell[0]).max(), np.abs(err[:, 0] - centre[0]).max(), abs(centre[0]), 1.0) * 1.3
        ax.set_xlim(min(centre[0], 0) - span, max(centre[0], 0) + span)
        ax.set_ylim(-span / 2, span / 2)
        ax.set_aspect("equal")  # equal scales: an ellipse's direction is what it looks like
        flagged = f"{r['degenerate']}/{r['n']} flagged degenerate"
        ax.set_title(f"{r['name']}\n{flagged}", fontsize=9)
        ax.set_xlabel("error along corridor (cm)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("error across corridor (cm)")
    axes[0][0].legend(fontsize=6, loc="lower left")
    fig.suptitle("AMOS figure 9: two scans in a 2 m hallway (ends out of range), "
                 f"{rows[0]['n']} noisy pairs, guess 20 cm short along it", fontsize=9)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    print(f"wrote {png}", file=sys.stderr)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=1000)
    ap.add_argument("--corridor-pairs", type=int, default=200)
    ap.add_argument("--matchers", nargs="*", default=list(MATCHERS))
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--png", type=Path, default=ROOT / "docs" / "corridor_covariance.png")
    args = ap.parse_args()

    rows = room(args.matchers, args.pairs, args.seed)
    print(f"\nRoom experiment (paper sec. 4.1, figure 8), {args.pairs} noisy pairs, truth 282 mm, 282 mm, 4.0 deg\n")
    print("| matcher | mean dx, dy (mm), da (deg) | sigma x, y (mm), a (deg) | paper mean | paper sigma "
          "| NEES mean / median (3 = honest) | NEES, real-laser noise model | ms per match | verdict |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        p = PAPER.get(r["name"])
        pm = "-" if p is None else f"{p[0][0]} / {p[0][1]} / {p[0][2]:.1f}"
        ps = "-" if p is None else f"{p[1][0]:.1f} / {p[1][1]:.1f} / {p[1][2]:.2f}"
        m, s = r["mean"], r["std"]
        print(f"| {r['name']} | {m[0]:.1f} / {m[1]:.1f} / {m[2]:.3f} | {s[0]:.2f} / {s[1]:.2f} / {s[2]:.3f} "
              f"| {pm} | {ps} | {r['nees_mean']:.2f} / {r['nees_median']:.2f} | {r['nees_real']:.2f} | {r['ms_median']:.2f} "
              f"| {verdict(r)} |")

    cor = corridor_experiment(args.matchers, args.corridor_pairs, args.seed, args.png)
    print(f"\nCorridor experiment (figure 9), {args.corridor_pairs} pairs, 2 m hallway, ends out of range\n")
    print("| matcher | major axis along corridor (|cos|) | mean sigma major / minor (m) | error spread along / across (m) "
          "| truth inside the 95 % ellipse | flagged degenerate |")
    print("|---|---|---|---|---|---|")
    for r in cor:
        spread = r["est"][:, :2].std(axis=0, ddof=1)
        print(f"| {r['name']} | {r['along']:.3f} | {r['sigma_major']:.3g} / {r['sigma_minor']:.3g} "
              f"| {spread[0]:.3g} / {spread[1]:.3g} | {100 * r['inside95']:.0f} % | {r['degenerate']}/{r['n']} |")


if __name__ == "__main__":
    main()
