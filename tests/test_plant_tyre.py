"""The Fiala brush tyre: linear at small slip with the given stiffness, saturating at mu Fz."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from plant_emulator.tyre import fiala_lateral_force_n, saturation_slip_rad

C_AXLE = 2 * 60000.0  # the controller's per-tyre Cf, doubled for the axle
LIMIT = 0.4 * 8000.0  # mu Fz


def test_small_slip_slope_is_the_cornering_stiffness():
    a = 1e-5
    assert fiala_lateral_force_n(a, C_AXLE, LIMIT) / a == pytest.approx(C_AXLE, rel=1e-3)


def test_saturates_at_mu_fz_with_zero_slope_and_stays():
    a_sl = saturation_slip_rad(C_AXLE, LIMIT)
    assert a_sl == pytest.approx(math.atan(3 * LIMIT / C_AXLE))
    just_below = fiala_lateral_force_n(a_sl * (1 - 1e-6), C_AXLE, LIMIT)
    assert just_below == pytest.approx(LIMIT, rel=1e-9)  # continuous at the sliding slip
    slope = (LIMIT - fiala_lateral_force_n(a_sl * 0.999, C_AXLE, LIMIT)) / (a_sl * 0.001)
    assert slope < 1e-4 * C_AXLE  # the cubic meets the limit tangentially
    for a in (a_sl, 2 * a_sl, 0.5, 1.2):
        assert fiala_lateral_force_n(a, C_AXLE, LIMIT) == LIMIT
        assert fiala_lateral_force_n(-a, C_AXLE, LIMIT) == -LIMIT


@given(st.floats(-1.5, 1.5), st.floats(1e3, 5e5), st.floats(0.0, 3e4))
def test_odd_bounded_and_below_the_linear_tyre(slip, stiffness, limit):
    f = fiala_lateral_force_n(slip, stiffness, limit)
    assert abs(f) <= limit * (1 + 1e-12)
    assert fiala_lateral_force_n(-slip, stiffness, limit) == pytest.approx(-f, abs=1e-9)
    assert abs(f) <= stiffness * abs(math.tan(slip)) * (1 + 1e-12) + 1e-9
    assert f * slip >= 0.0


@given(st.floats(0.0, 0.3), st.floats(0.0, 0.3))
def test_monotone_in_slip(a, b):
    lo, hi = sorted((a, b))
    assert fiala_lateral_force_n(lo, C_AXLE, LIMIT) <= fiala_lateral_force_n(hi, C_AXLE, LIMIT)


def test_zero_limit_gives_zero_force():
    assert fiala_lateral_force_n(0.1, C_AXLE, 0.0) == 0.0
    assert fiala_lateral_force_n(0.0, C_AXLE, 0.0) == 0.0
