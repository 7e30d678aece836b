"""The online estimate of the actuator's dead time (controller.law.dead_time_estimate): against
a lag driven by delayed commands, simulated here exactly, and in closed loop on an EPS slower
than the controller believes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.law.actuator_model import CommandHistory, lag_step
from controller.law.dead_time_estimate import DeadTimeEstimate, DeadTimeEstimateConfig

CONFIG = DeadTimeEstimateConfig()
BELIEF_S, TAU_S = 0.05, 0.08


def drive(true_dead_time_s: float, command, seconds: float = 4.0, noise_rad: float = 0.0,
          seed: int = 0, measured_after_s: float = 0.01, following=lambda t: True,
          est: DeadTimeEstimate | None = None, start_s: float = 0.0
          ) -> tuple[DeadTimeEstimate, list[float]]:
    """Commands ``command(t)`` sent every 20 ms into a first-order lag (TAU_S) behind
    ``true_dead_time_s``, simulated on a 1 ms grid; the wheel measured every 20 ms,
    ``measured_after_s`` after each command (the EPS's status frame); the estimate after each
    measurement. The history keeps what the node's does (the estimate's span and two periods)."""
    rng = np.random.default_rng(seed)
    est = est or DeadTimeEstimate(CONFIG, BELIEF_S, TAU_S)
    history = CommandHistory(CONFIG.span_s + 0.04)
    sent: list[tuple[float, float]] = []
    angle, t, estimates = 0.0, 0.0, []
    t = start_s
    for k in range(round(seconds / 0.02)):
        t_cmd = start_s + 0.02 * k
        u = command(t_cmd - start_s)
        history.add(t_cmd, u)
        sent.append((t_cmd, u))
        t_meas = t_cmd + measured_after_s
        while t < t_meas - 1e-12:
            acting = [v for s, v in sent if s + true_dead_time_s <= t + 1e-12]
            angle = lag_step(angle, acting[-1] if acting else 0.0, 0.001, TAU_S)
            t += 0.001
        estimates.append(est.update(t_meas, angle + noise_rad * rng.standard_normal(),
                                    history, following(t_meas - start_s)))
    return est, estimates


def sweep(t: float) -> float:
    """A steering sweep of 2 deg at 0.5-1.5 Hz, as a lane change asks."""
    return math.radians(2.0) * math.sin(2.0 * math.pi * (0.5 + 0.25 * t) * t)


@pytest.mark.parametrize("true_s", [0.02, 0.05, 0.08, 0.11, 0.16])
def test_the_estimate_finds_the_dead_time_of_a_delayed_lag(true_s: float) -> None:
    est, estimates = drive(true_s, sweep)
    assert estimates[-1] == pytest.approx(true_s, abs=0.0051)
    assert est.evidence_s >= CONFIG.min_evidence_s


@pytest.mark.parametrize("measured_after_s", [0.003, 0.007, 0.0135, 0.019])
def test_the_estimate_holds_whenever_the_wheel_is_measured(measured_after_s: float) -> None:
    """The status frame comes at any phase of the command cycle: the window then ends within
    a sub-step, whose remainder is the lag's exact response to the command in force."""
    _, estimates = drive(0.11, sweep, measured_after_s=measured_after_s)
    assert estimates[-1] == pytest.approx(0.11, abs=0.0051)


def test_the_estimate_holds_through_the_sensor_s_noise() -> None:
    """The emulated EPS's angle noise (0.0005 rad) and quantum do not move it off by more
    than a grid step."""
    _, estimates = drive(0.11, sweep, noise_rad=0.0005)
    assert estimates[-1] == pytest.approx(0.11, abs=0.0051)


def test_a_right_belief_is_not_moved_by_the_noise() -> None:
    """With the belief right, two neighbouring candidates explain the noisy wheel about as
    well: the estimate stays on the belief rather than flipping between them."""
    _, estimates = drive(BELIEF_S, sweep, seconds=8.0, noise_rad=0.0005)
    assert set(estimates) == {BELIEF_S}


def test_without_excitation_the_belief_stands() -> None:
    """A wheel held still tells nothing about the delay: the belief is kept."""
    est, estimates = drive(0.12, lambda t: 0.01)
    assert set(estimates) == {BELIEF_S}
    assert est.evidence_s == 0.0


def test_the_belief_stands_until_enough_evidence() -> None:
    _, estimates = drive(0.12, sweep, seconds=0.4)
    assert set(estimates) == {BELIEF_S}


def test_commands_that_do_not_reach_back_far_enough_are_not_used() -> None:
    """Right after the commands begin, a full window's commands a whole candidate before it
    are not all known: nothing is learned until they are (0.2 s window + 0.25 s)."""
    est, _ = drive(0.11, sweep, seconds=0.44)
    assert est.evidence_s == 0.0
    est, _ = drive(0.11, sweep, seconds=0.6)
    assert est.evidence_s > 0.0


def test_nothing_is_learnt_while_the_actuator_does_not_follow() -> None:
    """While the driver holds the wheel (or the EPS is not active) the wheel does not follow
    the commands: those windows, and the ones reaching back into that time, are not used."""
    est, estimates = drive(0.11, sweep, following=lambda t: t < 0.1 or t > 10.0)
    assert set(estimates) == {BELIEF_S} and est.evidence_s == 0.0
    est, estimates = drive(0.11, sweep, seconds=6.0, following=lambda t: t > 2.0)
    assert estimates[round(2.4 / 0.02)] == BELIEF_S   # 2.0 + the window + 0.25 s not yet
    assert estimates[-1] == pytest.approx(0.11, abs=0.0051)


@pytest.mark.parametrize("back_s", [3.0, 1.0e4])
def test_a_clock_that_steps_back_restarts_the_window_and_keeps_the_estimate(back_s) -> None:
    """The node's clock stepped back (its time line restarts): the estimate keeps what it
    learnt, and learns on in the new time line (no negative time, no overflow)."""
    est, _ = drive(0.11, sweep)
    assert est.dead_time_s == pytest.approx(0.11, abs=0.0051)
    evidence = est.evidence_s
    est, estimates = drive(0.11, sweep, est=est, start_s=4.0 - back_s)
    assert estimates[-1] == pytest.approx(0.11, abs=0.0051)
    assert est.evidence_s > evidence


def test_bad_measurements_change_nothing() -> None:
    est, _ = drive(0.11, sweep)
    before, evidence = est.dead_time_s, est.evidence_s
    history = CommandHistory(1.0)
    assert est.update(math.nan, 0.0, history) == before
    assert est.update(10.0, math.inf, history) == before
    assert (est.dead_time_s, est.evidence_s) == (before, evidence)


def test_a_belief_beyond_the_candidates_is_refused() -> None:
    with pytest.raises(ValueError, match="believed dead time"):
        DeadTimeEstimate(CONFIG, CONFIG.max_dead_time_s + 0.01, TAU_S)


@pytest.mark.parametrize(("field", "value"), [
    ("enabled", 1), ("max_dead_time_s", 0.0), ("max_dead_time_s", 2.0), ("step_s", math.nan),
    ("window_s", -0.1), ("step_s", 0.5), ("forget_s", True), ("min_evidence_s", math.inf),
    ("switch_margin", 1.0), ("switch_margin", -0.1),
])
def test_bad_settings_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        DeadTimeEstimateConfig(**{field: value})


def test_in_closed_loop_an_eps_slower_than_believed_is_learnt() -> None:
    """The 80 km/h lane change on an EPS of 80 ms dead time and 120 ms lag while the
    controller believes 50 and 80 ms: with the belief alone the tubesteer profile ran 0.27 m
    wide; the estimate (about 105 ms within the first curve: most of the slower lag shows as
    delay) keeps it at 0.14 m (0.085 m on the believed EPS: the path asks 0.4 g)."""
    from hil.harness import RunSpec, run_lockstep
    from hil.report import run_metrics
    from hil.scenario import load_scenario, with_values

    scenario = with_values(load_scenario("paper_80kph_mu06_nominal"), {
        "actuator.dead_time_s": 0.08, "actuator.time_constant_s": 0.12})
    data = run_lockstep(scenario, RunSpec(profile="tubesteer"))
    m = run_metrics(data)
    assert m["max_abs_e_y_m"] <= 0.16
    assert m["max_abs_command_rate_degps"] <= 15.0 + 1e-9
    assert 0.09 <= data.cycles[-1].dead_time_s <= 0.12
