"""Design files: the offline design built once (controller prepare), loaded by run --design,
refused when built from another configuration."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from controller.__main__ import main as controller_main
from controller.law.design_cache import FORMAT, DesignCacheError, load_designs, save_designs
from controller.node.authentication import SecOcParams
from controller.node.identity import design_key
from controller.node.params import profile_defaults
from controller.node.prepare import build


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and np.array_equal(a, b)
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(_same(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    if isinstance(a, tuple):
        return isinstance(b, tuple) and len(a) == len(b) and all(map(_same, a, b))
    return a == b or (a != a and b != b)  # NaN


@pytest.mark.parametrize("profile", ["tubesteer", "paper"])
def test_a_design_file_gives_back_the_same_design(profile: str, tmp_path) -> None:
    setup = profile_defaults(profile)
    designs = build(setup, [12.0, 22.0])
    assert len(designs) >= 2
    path = tmp_path / "design.npz"
    save_designs(path, designs, design_key(setup))
    loaded = load_designs(path, design_key(setup))
    assert loaded.keys() == designs.keys()
    assert all(_same(designs[v], loaded[v]) for v in designs)


def test_a_design_of_another_configuration_or_a_bad_file_is_refused(tmp_path) -> None:
    setup = profile_defaults("tubesteer")
    path = tmp_path / "design.npz"
    save_designs(path, build(setup, [15.0]), design_key(setup))
    other = dataclasses.replace(setup, vehicle=dataclasses.replace(setup.vehicle,
                                                                   mass_kg=1500.0))
    with pytest.raises(DesignCacheError, match="another configuration"):
        load_designs(path, design_key(other))
    assert design_key(setup, "9.9") != design_key(setup)
    # shadow mode changes what the node does with the law's output, not the law
    shadow = dataclasses.replace(setup, node=dataclasses.replace(setup.node, shadow=True))
    assert design_key(shadow) == design_key(setup)
    # and so do the key files: a design made on the bench serves the car with its own key
    keyed = dataclasses.replace(setup, secoc=SecOcParams("/etc/tubesteer/secoc.key",
                                                         "/var/lib/tubesteer/freshness"))
    assert design_key(keyed) == design_key(setup)
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a design")
    with pytest.raises(DesignCacheError, match="not a design file"):
        load_designs(junk, design_key(setup))


def test_a_file_naming_a_class_outside_the_control_law_is_refused(tmp_path) -> None:
    path = tmp_path / "evil.npz"
    meta = {"format": FORMAT, "key": "k", "designs": {"10.0": {
        "__dataclass__": "subprocess:Popen", "fields": {"args": ["true"]}}}}
    np.savez(path, meta=np.array(json.dumps(meta)))
    with pytest.raises(DesignCacheError, match="cannot be rebuilt"):
        load_designs(path, "k")


def test_prepare_then_run_with_the_design(tmp_path, capsys) -> None:
    csv = tmp_path / "path.csv"
    csv.write_text("x_m,y_m\n" + "".join(f"{x},0.0\n" for x in range(0, 100, 2)))
    design = tmp_path / "design.npz"
    assert controller_main(["prepare", "--out", str(design), "--speeds", "10:12"]) == 0
    assert "wrote 5 speed points of the tubesteer profile" in capsys.readouterr().err
    assert controller_main(["run", "--path", str(csv), "--design", str(design),
                            "--duration", "0.2"]) == 0
    assert "loaded 5 speed points" in capsys.readouterr().err
    # a design built for one tube is not another tube's
    assert controller_main(["run", "--path", str(csv), "--design", str(design),
                            "--tube", "rigorous", "--duration", "0.2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another configuration" in err[0]
    assert controller_main(["run", "--path", str(csv), "--design", str(design),
                            "--speeds", "10:20"]) == 2
    assert "--speeds with --design" in capsys.readouterr().err


def test_a_file_whose_array_lies_outside_its_data_is_refused(tmp_path) -> None:
    """The arrays lie end to end in one entry per dtype; an offset or shape beyond it (a
    truncated or edited file) is refused, not read past."""
    path = tmp_path / "bad.npz"
    meta = {"format": FORMAT, "key": "k", "designs": {"10.0": {"__tuple__": [
        {"__array__": ["<f8", 2, [3]]}]}}}
    np.savez(path, meta=np.array(json.dumps(meta)), **{"dtype_<f8": np.zeros(4)})
    with pytest.raises(DesignCacheError, match="cannot be rebuilt"):
        load_designs(path, "k")
    meta["designs"]["10.0"]["__tuple__"][0]["__array__"] = ["<f8", 1, [3]]
    np.savez(path, meta=np.array(json.dumps(meta)), **{"dtype_<f8": np.arange(4.0)})
    assert np.array_equal(load_designs(path, "k")[10.0][0], [1.0, 2.0, 3.0])
