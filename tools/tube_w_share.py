"""W's share of the probabilistic tube's a_y margin against the residuals it comes from:
``python -m tools.tube_w_share``. Not a test.

    python -m tools.tube_w_share [--runs-dir out/w_runs] [--reuse]

The tubesteer probabilistic tube takes W's share of the a_y margin at stage k as z_q times the
standard deviation of Ca e_k, e_(k+1) = A_K e_k + w_k, with the residuals w_k independent
from stage to stage and each uniform in the box ``w_halfwidth`` (variance h^2 / 3). This tool
runs (or, with ``--reuse``, reads) the recordings ``tools.make_w`` makes W from, takes their
one-step residuals (``controller identify-w --source truth``) and prints the margin at a few
stages of the 60 and 80 km/h designs under four models of w:

* the shipped tube's (the box, uniform, independent);
* the residuals' own covariance, independent from stage to stage;
* the residuals' own covariance, each state's residual a first-order autoregression with its
  lag-1 correlation in the recordings (the residual is mostly model error that changes with
  the state, so it persists from one 20 ms sample to the next);
* the residuals' own covariance, held over the whole horizon.

Also the residuals' standard deviation against h / sqrt(3), and their lag-1 and lag-5
correlations.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from statistics import NormalDist

import numpy as np

from controller.identify import residuals
from controller.law.lookahead_mpc import design
from controller.node.params import profile_defaults
from tools.make_w import run_matrix

SPEEDS_KMH = (60.0, 80.0)
STATES = residuals.STATES[:4]


def lag_correlation(samples: list[residuals.ResidualSamples], lag: int) -> np.ndarray:
    """Per state, the residuals' correlation with themselves ``lag`` samples on, within each
    recording, pooled (about zero mean: the uncentred products)."""
    num = np.zeros(5)
    den = np.zeros(5)
    for s in samples:
        w = s.residuals
        if w.shape[0] > lag:
            num += (w[:-lag] * w[lag:]).sum(axis=0)
            den += (w * w).sum(axis=0)
    return np.divide(num, den, out=np.zeros(5), where=den > 0)


def margins(a_k: np.ndarray, c: np.ndarray, horizon: int, cov: np.ndarray,
            rho: np.ndarray | None, held: bool = False) -> np.ndarray:
    """z_q-free standard deviation of c e_k at stages 1..horizon for e_0 = 0 and residuals of
    covariance ``cov``: independent (``rho`` None), first-order autoregressive with per-state
    step correlation ``rho``, or one draw held over the horizon (``held``)."""
    n = a_k.shape[0]
    if held:
        gain, power, out = np.zeros(n), np.eye(n), []
        for _ in range(horizon):
            gain = gain + c @ power
            power = a_k @ power
            out.append(gain @ cov @ gain)
        return np.sqrt(np.array(out))
    r = np.zeros((n, n)) if rho is None else np.diag(rho)
    joint_a = np.block([[a_k, np.eye(n)], [np.zeros((n, n)), r]])
    joint = np.zeros((2 * n, 2 * n))
    joint[n:, n:] = cov  # the residual of stage 0, stationary
    drive = np.zeros((2 * n, 2 * n))
    drive[n:, n:] = cov - r @ cov @ r.T
    out = []
    for _ in range(horizon):
        joint = joint_a @ joint @ joint_a.T + drive
        out.append(c @ joint[:n, :n] @ c)
    return np.sqrt(np.array(out))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.tube_w_share",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--runs-dir", default="out/w_runs", metavar="DIR",
                        help="the recordings of tools.make_w (default: out/w_runs)")
    parser.add_argument("--reuse", action="store_true",
                        help="keep recordings that exist instead of running them again")
    args = parser.parse_args(argv)
    params = profile_defaults("tubesteer")
    cfg = params.lookahead
    recordings = [str(p) for p in run_matrix(Path(args.runs_dir), args.reuse)]
    _, samples = residuals.identify(recordings, params, 0.99, "truth")
    w = np.vstack([s.residuals for s in samples])
    box = np.asarray(cfg.w_halfwidth, dtype=float)
    cov = w.T @ w / w.shape[0]
    cov[4, :] = cov[:, 4] = 0.0  # the wheel's row is zero to rounding (identification.md)
    lag1, lag5 = lag_correlation(samples, 1), lag_correlation(samples, 5)
    print(f"{w.shape[0]} residual samples of {len(samples)} recordings\n")
    print("| state | RMS | h / sqrt(3) (the shipped box's) | lag-1 correlation | lag-5 |")
    print("|---|---|---|---|---|")
    for i, name in enumerate(STATES):
        print(f"| {name} | {np.sqrt(cov[i, i]):.3g} | {box[i] / np.sqrt(3):.3g} | "
              f"{lag1[i]:.3f} | {lag5[i]:.3f} |")
    zq = NormalDist().inv_cdf(cfg.quantile)
    shipped = np.diag(box**2 / 3.0)
    for kmh in SPEEDS_KMH:
        d = design(params.vehicle, params.actuator, cfg, kmh / 3.6)
        dm = d.model.discrete(cfg.sample_time_s)
        a_k = dm.Ad + np.outer(dm.Bu, d.K)
        stages = sorted({int(d.ay_stages[0]), 10, 20, 40, cfg.horizon})
        rows = {
            "the shipped tube: the box, uniform, independent": margins(
                a_k, d.model.Ca, cfg.horizon, shipped, None),
            "the residuals' covariance, independent": margins(
                a_k, d.model.Ca, cfg.horizon, cov, None),
            "the residuals' covariance, each state's lag-1 correlation": margins(
                a_k, d.model.Ca, cfg.horizon, cov, np.clip(lag1, 0.0, 0.999)),
            "the residuals' covariance, held over the horizon": margins(
                a_k, d.model.Ca, cfg.horizon, cov, None, held=True),
        }
        print(f"\nW's share of the a_y margin [m/s^2] at {kmh:.0f} km/h (quantile "
              f"{cfg.quantile}), stages {', '.join(map(str, stages))} (the first: the first "
              f"constrained one)\n")
        print("| residuals | " + " | ".join(f"stage {k}" for k in stages) + " |")
        print("|---|" + "---|" * len(stages))
        for name, sd in rows.items():
            print(f"| {name} | " + " | ".join(f"{zq * sd[k - 1]:.2f}" for k in stages) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
