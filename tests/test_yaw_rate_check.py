"""The gyro against the pose (controller.node.yaw_rate_check): silent on a healthy gyro with noisy
poses, a stuck or offset gyro found at its threshold and not just below it, abstaining without
the pose's accuracy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.node.yaw_rate_check import YawRateCheck, YawRateCheckConfig

STD = 0.002  # the pose's heading noise, as reported [rad]
THRESHOLD = 6.0 * math.hypot(STD, STD) + 0.005  # over a 0.2 s window [rad]


def drive(check: YawRateCheck, duration_s: float, true_rate, gyro, *, noise: float = 0.0,
          t0: float = 0.0, seed: int = 1, std: float = STD) -> list[tuple[float, bool]]:
    """Gyro at 100 Hz and poses at 50 Hz from ``t0``; the verdict at each pose."""
    rng = np.random.default_rng(seed)
    heading, verdicts = 0.0, []
    for k in range(round(duration_s / 0.01)):
        t = t0 + 0.01 * k
        check.on_yaw_rate(t, gyro(t))
        if k % 2 == 0:
            check.on_pose(t, heading + rng.normal(0.0, noise), std)
            verdicts.append((t, check.implausible))
        heading += true_rate(t) * 0.01
    return verdicts


def weaving(t: float) -> float:
    return 0.3 * math.sin(1.5 * t)


def test_a_healthy_gyro_with_noisy_poses_is_never_implausible():
    verdicts = drive(YawRateCheck(), 120.0, weaving, weaving, noise=STD)
    assert not any(bad for _, bad in verdicts)


def test_a_stuck_gyro_is_found_and_a_healthy_one_clears_it():
    check = YawRateCheck()

    def gyro(t: float) -> float:
        return weaving(5.0) if 5.0 <= t < 8.0 else weaving(t)

    verdicts = drive(check, 12.0, weaving, gyro, noise=STD)
    found = next(t for t, bad in verdicts if bad)
    assert 5.0 < found < 6.5
    assert not verdicts[-1][1]  # healthy again since 8 s


@pytest.mark.parametrize(("offset", "found"), [(1.05 * THRESHOLD / 0.2, True),
                                              (0.95 * THRESHOLD / 0.2, False)],
                         ids=["just-past", "just-below"])
def test_a_gyro_offset_at_the_threshold(offset: float, found: bool):
    verdicts = drive(YawRateCheck(), 3.0, lambda t: 0.1, lambda t: 0.1 + offset)
    assert any(bad for _, bad in verdicts) is found


def test_without_the_pose_s_accuracy_the_check_abstains():
    verdicts = drive(YawRateCheck(), 3.0, lambda t: 0.1, lambda t: 0.5, std=0.0)
    assert not any(bad for _, bad in verdicts)


def test_off_and_reset():
    off = YawRateCheck(YawRateCheckConfig(poses=0))
    assert not any(bad for _, bad in drive(off, 3.0, lambda t: 0.1, lambda t: 0.5))
    check = YawRateCheck()
    drive(check, 3.0, lambda t: 0.1, lambda t: 0.5)
    assert check.implausible
    check.reset()
    assert not check.implausible and math.isnan(check.last_residual_rad)
