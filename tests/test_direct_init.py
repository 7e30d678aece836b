"""controller.direct_init: the constructor of hot frozen results, and what it refuses."""

from __future__ import annotations

import dataclasses
import functools
import inspect

import numpy as np
import pytest

from controller.direct_init import direct_init
from controller.limiter import LimitedCommand
from controller.model import SteadyState
from controller.modes import ModeInputs, ModeState
from controller.mpc import MpcResult, _Plan
from controller.preview import PreviewResult

HOT = [LimitedCommand, SteadyState, ModeInputs, ModeState, MpcResult, _Plan, PreviewResult]


def _generated_signature(cls: type) -> inspect.Signature:
    """The signature dataclasses itself gives a copy of ``cls`` (its own __init__)."""
    plain = dataclasses.make_dataclass(
        "Plain", [(f.name, object, dataclasses.field(default=f.default))
                  if f.default is not dataclasses.MISSING else (f.name, object)
                  for f in dataclasses.fields(cls)], frozen=True)
    return inspect.signature(plain)


@pytest.mark.parametrize("cls", HOT, ids=lambda c: c.__name__)
def test_the_hot_results_take_the_dataclass_parameters_and_stay_frozen(cls):
    params = inspect.signature(cls).parameters
    generated = _generated_signature(cls).parameters
    assert [(p.name, p.default) for p in params.values()] == [
        (p.name, p.default) for p in generated.values()]
    values = [object() for _ in params]
    by_position, by_name = cls(*values), cls(**dict(zip(params, values, strict=True)))
    for made in (by_position, by_name):
        assert [getattr(made, name) for name in params] == values
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(by_name, next(iter(params)), 1.0)


def test_equality_hash_repr_and_replace_stay_the_dataclass_ones():
    a = ModeState()
    b = ModeState()
    assert a == b and hash(a) == hash(b) and repr(a) == repr(b)
    c = dataclasses.replace(a, degraded_since_s=1.5)
    assert c.degraded_since_s == 1.5 and c != a and c.mode is a.mode


def test_a_cached_property_still_works():
    @direct_init
    @dataclasses.dataclass(frozen=True)
    class Twice:
        value: float
        extra: int = 3

        @functools.cached_property
        def doubled(self) -> float:
            return 2.0 * self.value

    made = Twice(2.5)
    assert made.extra == 3 and made.doubled == 5.0 and made.doubled is made.doubled


@pytest.mark.parametrize("kind", ["plain class", "not frozen", "slots", "post_init",
                                  "factory", "init=False"])
def test_what_it_cannot_reproduce_is_refused(kind):
    def make() -> type:
        if kind == "plain class":
            class Plain:
                pass
            return Plain
        if kind == "not frozen":
            @dataclasses.dataclass
            class Mutable:
                x: float
            return Mutable
        if kind == "slots":
            @dataclasses.dataclass(frozen=True, slots=True)
            class Slotted:
                x: float
            return Slotted
        if kind == "post_init":
            @dataclasses.dataclass(frozen=True)
            class Checked:
                x: float

                def __post_init__(self) -> None:
                    pass
            return Checked
        if kind == "factory":
            @dataclasses.dataclass(frozen=True)
            class Factory:
                x: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2))
            return Factory

        @dataclasses.dataclass(frozen=True)
        class Derived:
            x: float
            y: float = dataclasses.field(init=False, default=0.0)
        return Derived

    with pytest.raises(TypeError, match="direct_init"):
        direct_init(make())
