"""tools.tube_w_share: its propagation reproduces the design's own W share, and its correlated
models reach the held one as the correlation goes to 1."""

from __future__ import annotations

from statistics import NormalDist

import numpy as np

from controller.identify.residuals import ResidualSamples
from controller.law.lookahead_mpc import design
from controller.node.params import profile_defaults
from tools.tube_w_share import lag_correlation, margins


def _closed_loop(speed_mps: float):
    params = profile_defaults("tubesteer")
    d = design(params.vehicle, params.actuator, params.lookahead, speed_mps)
    dm = d.model.discrete(params.lookahead.sample_time_s)
    return params.lookahead, d, dm.Ad + np.outer(dm.Bu, d.K)


def test_the_independent_box_model_is_the_design_s_own_w_share() -> None:
    cfg, d, a_k = _closed_loop(22.0)
    box = np.asarray(cfg.w_halfwidth)
    sd = margins(a_k, d.model.Ca, cfg.horizon, np.diag(box**2 / 3.0), None)
    zq = NormalDist().inv_cdf(cfg.quantile)
    np.testing.assert_allclose(zq * sd, zq * np.sqrt(d.variance_ay), rtol=1e-9)


def test_a_correlation_near_1_is_the_residual_held_over_the_horizon() -> None:
    _, d, a_k = _closed_loop(17.0)
    cov = np.diag([1e-7, 1e-5, 1e-8, 2e-5, 0.0])
    held = margins(a_k, d.model.Ca, 20, cov, None, held=True)
    near = margins(a_k, d.model.Ca, 20, cov, np.full(5, 0.99999))
    independent = margins(a_k, d.model.Ca, 20, cov, np.zeros(5))
    np.testing.assert_allclose(near, held, rtol=1e-3)
    np.testing.assert_allclose(independent, margins(a_k, d.model.Ca, 20, cov, None))
    assert held[-1] > 1.5 * independent[-1]  # persistence is what the margin grows with


def test_the_lag_correlation_is_taken_within_each_recording() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4000, 5))
    white = ResidualSamples("a", x, np.zeros(4000))
    ramp = np.outer(np.ones(200), np.ones(5))
    steady = ResidualSamples("b", ramp, np.zeros(200))
    assert np.all(np.abs(lag_correlation([white], 1)) < 0.05)
    np.testing.assert_allclose(lag_correlation([steady], 1), 199 / 200)
