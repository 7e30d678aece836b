"""The winding road drawn at random: its curvature, its demand at the speed, its scenario."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.geometry import peak_lateral_acceleration_mps2
from hil.scenario import ScenarioError, load_scenario, with_values
from hil.winding_road import CLOTHOID_M, winding_road, winding_road_curvature

KMH80 = 80.0 / 3.6


@pytest.mark.parametrize("seed", [0, 1, 7, 123456])
def test_the_road_is_straight_at_both_ends_and_its_curvature_continuous(seed: int) -> None:
    s, kappa = winding_road_curvature(seed, KMH80, length_m=600.0,
                                      peak_lateral_acceleration_mps2=3.3)
    spacing = s[1] - s[0]
    assert s[-1] >= 60.0 + 600.0 + 120.0 - 1.0
    assert np.all(kappa[s < 60.0 - spacing] == 0.0) and np.all(kappa[s > s[-1] - 119.0] == 0.0)
    # never more than the peak at the speed, and no faster change than the shortest clothoid's
    assert np.max(np.abs(kappa)) * KMH80**2 <= 3.3 + 1e-9
    steepest = 2 * 3.3 / KMH80**2 / CLOTHOID_M[0] * spacing
    assert np.max(np.abs(np.diff(kappa))) <= steepest * 1.01
    assert np.count_nonzero(kappa) > 0.5 * kappa.size  # it winds


def test_a_seed_draws_one_road_and_another_seed_another() -> None:
    _, a = winding_road_curvature(3, KMH80)
    _, b = winding_road_curvature(3, KMH80)
    _, c = winding_road_curvature(4, KMH80)
    assert np.array_equal(a, b)
    assert a.size != c.size or not np.array_equal(a, c)


def test_the_path_has_the_curvature_it_was_laid_with() -> None:
    s, kappa = winding_road_curvature(5, KMH80)
    path = winding_road(5, KMH80)
    assert path.length_m == pytest.approx(s[-1], rel=1e-3)
    assert path.x_m[0] == 0.0 and path.y_m[0] == 0.0 and path.heading_rad[0] == pytest.approx(0.0)
    inner = (path.s_m > 10.0) & (path.s_m < path.length_m - 10.0)
    laid = np.interp(path.s_m[inner], s, kappa)
    # the path's curvature is smoothed over a window: within a few percent of the peak
    assert np.max(np.abs(path.curvature_1pm[inner] - laid)) < 0.05 * np.max(np.abs(kappa))


def test_the_road_asks_the_same_lateral_acceleration_at_every_speed() -> None:
    slow = peak_lateral_acceleration_mps2(winding_road(2, 50.0 / 3.6), 50.0 / 3.6)
    fast = peak_lateral_acceleration_mps2(winding_road(2, 100.0 / 3.6), 100.0 / 3.6)
    assert slow == pytest.approx(fast, rel=0.02) and 2.0 < fast <= 3.3 * 1.01


def test_at_walking_pace_no_curve_is_tighter_than_the_smallest_radius() -> None:
    _, kappa = winding_road_curvature(1, 1.0, min_radius_m=15.0)
    assert np.max(np.abs(kappa)) == pytest.approx(1.0 / 15.0)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"seed": -1}, "seed"), ({"seed": 1.5}, "seed"), ({"seed": True}, "seed"),
    ({"seed": 1, "speed_mps": 0.0}, "speed_mps"),
    ({"seed": 1, "peak_lateral_acceleration_mps2": float("nan")},
     "peak_lateral_acceleration_mps2"),
    ({"seed": 1, "lead_in_m": -1.0}, "lead_in_m"), ({"seed": 1, "min_radius_m": 0.0},
                                                    "min_radius_m")])
def test_bad_arguments_are_refused_by_name(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        winding_road(**{"speed_mps": KMH80, **kwargs})


def test_the_packaged_scenario_and_a_campaign_s_values_draw_their_road() -> None:
    scenario = load_scenario("winding_road_80kph_mu09")
    assert scenario.path.length_m > 700.0
    other = with_values(scenario, {"path.seed": 2})
    assert other.path.length_m != scenario.path.length_m
    faster = with_values(scenario, {"initial.speed_kmh": 100.0})
    assert 2.0 < faster.peak_demand_mps2 <= 3.3 * 1.01
    # a driver who speeds up from 60 to 100 km/h meets the road drawn for 100 km/h, not
    # curves sized for 60 that would ask 0.9 g at 100
    speeding = with_values(scenario, {"initial.speed_kmh": 60.0, "driver.speed_kmh": 100.0})
    assert speeding.path.length_m == faster.path.length_m
    assert speeding.path.sample(300.0) == faster.path.sample(300.0)


def test_a_bad_road_in_a_scenario_file_names_the_path_table(tmp_path: Path) -> None:
    text = Path(load_scenario("winding_road_80kph_mu09").source).read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("seed = 1", "seed = -3"))
    with pytest.raises(ScenarioError, match=r"\[path\].*seed"):
        load_scenario(str(bad))
