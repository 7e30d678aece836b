"""``dump_params`` is the inverse of ``parse_params``: every table of the controller's
parameters, both profiles' defaults and non-default values, round-trips exactly."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace

import pytest

from controller.law.disturbance import (
    ContinuousDisturbance,
    DisturbanceBox,
    ParameterRangeDisturbance,
    ParameterRanges,
)
from controller.law.mpc_config import TubeKind
from controller.node.params import dump_params, parse_params, profile_defaults


@pytest.mark.parametrize("profile", ["tubesteer", "paper"])
def test_the_defaults_of_each_profile_round_trip(profile: str):
    p = profile_defaults(profile)
    text = dump_params(p)
    assert parse_params(text) == p
    doc = tomllib.loads(text)
    assert doc["mpc"]["profile"] == profile
    # complete: every table is written, tuples as lists, enums by value
    assert set(doc) >= {"vehicle", "disturbance", "mpc", "estimator", "lookahead", "node",
                        "limits", "actuator", "blend"}
    assert doc["mpc"]["tube"] == p.mpc.tube.value
    assert doc["lookahead"]["tube"] == p.lookahead.tube.value
    assert isinstance(doc["lookahead"]["w_halfwidth"], list)
    assert doc["disturbance"] == {"per_sample": list(p.disturbance.halfwidth)}


def test_non_default_parameters_round_trip():
    base = profile_defaults("tubesteer")
    p = replace(base,
                vehicle=replace(base.vehicle, mass_kg=1234.5),
                disturbance=ContinuousDisturbance((0.1, 0.2, 0.03, 0.04)),
                actuator=replace(base.actuator, dead_time_s=0.03, time_constant_s=0.1),
                lookahead=replace(base.lookahead, horizon=12, tube=TubeKind.RIGOROUS,
                                  quantile=0.95,
                                  w_halfwidth=(0.001, 0.01, 0.002, 0.02, 0.001),
                                  weights=replace(base.lookahead.weights, input_weight=3.0)),
                node=replace(base.node, offset_free=True, solver_failures_to_fault=7))
    assert parse_params(dump_params(p)) == p
    paper = profile_defaults("paper")
    q = replace(paper, mpc=replace(paper.mpc, horizon=6, tube=TubeKind.RIGOROUS,
                                   solver="osqp",
                                   bounds=replace(paper.mpc.bounds, lateral_error_max_m=1.5)),
                disturbance=ParameterRangeDisturbance(ParameterRanges(mass_kg=(1000.0, 1500.0)),
                                                      (0.1, 0.2, 0.01, 0.02), 0.05),
                estimator=replace(paper.estimator, disturbance_state=True,
                                  process_noise_bound=(0.01, 0.02, 0.03, 0.04)))
    assert parse_params(dump_params(q)) == q
    r = replace(paper, disturbance=DisturbanceBox((0.001, 0.002, 0.003, 0.004)))
    assert parse_params(dump_params(r)) == r


def test_a_changed_variable_length_field_is_written_and_read_back():
    # tuple[float, ...] fields (the preview's points): any length round-trips
    p = profile_defaults("paper")
    p = replace(p, preview=replace(p.preview, multipliers=(1.0, 2.0), weights=(0.6, 0.4)))
    assert parse_params(dump_params(p)) == p


def test_floats_are_written_exactly():
    p = profile_defaults("paper")
    p = replace(p, mpc=replace(p.mpc, bounds=replace(
        p.mpc.bounds, steering_angle_max_rad=math.radians(25.0) - 1e-13)))
    assert parse_params(dump_params(p)).mpc.bounds == p.mpc.bounds
