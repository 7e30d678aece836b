"""The ISO 3888-1 scenario's two lines: the centreline and one planned inside the cones."""

from __future__ import annotations

import numpy as np
import pytest

from hil.scenario import ScenarioError, load_scenario


def test_the_iso_scenario_takes_a_planned_line_and_refuses_an_unknown_one(tmp_path):
    planned = load_scenario("iso3888_1_planned_60kph_mu1")
    centre = load_scenario("iso3888_1_60kph_mu1")
    assert planned.corridors is not None
    peak = np.abs(planned.path.curvature_1pm).max()
    assert peak < 0.5 * np.abs(centre.path.curvature_1pm).max()
    bad = tmp_path / "bad.toml"
    bad.write_text(centre.text.replace('kind = "iso3888_1"', 'kind = "iso3888_1"\nline = "x"'))
    with pytest.raises(ScenarioError, match="line must be"):
        load_scenario(str(bad))


@pytest.mark.parametrize(("content", "message"), [
    (b"name = 'x'\n\xff\xfe\n", "not UTF-8"),
    (b"name = 'x'\nduration_s = 1" + b"0" * 400 + b"\n", "duration_s is out of range"),
    (b"name = 'x'\nd = " + b"[" * 5000 + b"]" * 5000 + b"\n", "nested too deep"),
])
def test_a_scenario_file_that_breaks_the_toml_reader_is_refused_naming_why(tmp_path, content,
                                                                           message):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(content)
    with pytest.raises(ScenarioError, match=message):
        load_scenario(str(bad))
