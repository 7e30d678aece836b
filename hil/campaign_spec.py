"""The spec of a campaign (``python -m hil campaign``, :mod:`hil.campaign`): its TOML, the
distributions of ``[vary]`` and the plan of runs it makes; pure, no Dask and no runs."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from controller.law.mpc_config import PROFILES
from controller.node.params import ControllerParams, ParamsError, parse_params
from hil.scenario import (
    PLANT_TABLES,
    VALUE_KEYS,
    Scenario,
    ScenarioError,
    load_scenario,
    with_values,
)

CONTROLLERS = ("robust", "conventional")
DISTRIBUTIONS = ("uniform", "normal", "choice", "grid")
SPEC_KEYS = {"name", "base", "profiles", "controllers", "runs", "seed", "duration_s", "config",
             "vary"}
#: the prefix of a varied key of the controller config
CONTROLLER_PREFIX = "controller."
#: the varied keys the campaign sets itself
SEED_KEY = "sensors.seed"
MAX_RUNS = 100_000
MAX_ROWS = 1_000_000
#: the longest duration_s [s], as ``hil run --duration``'s (a run keeps its cycles in memory)
MAX_DURATION_S = 3600.0
#: the journal of finished runs in DIR, one JSON object a line


class SpecError(ValueError):
    """A campaign spec or argument that cannot be used; the message names the key."""


@dataclass(frozen=True)
class Vary:
    """One varied key: ``kind`` one of :data:`DISTRIBUTIONS` and its ``values`` (uniform: low,
    high; normal: mean, standard deviation; choice and grid: the values)."""

    key: str
    kind: str
    values: tuple[Any, ...]

    @property
    def random(self) -> bool:
        return self.kind != "grid"

    def draw(self, rng: np.random.Generator) -> Any:
        if self.kind == "uniform":
            return float(rng.uniform(self.values[0], self.values[1]))
        if self.kind == "normal":
            return float(rng.normal(self.values[0], self.values[1]))
        return self.values[int(rng.integers(len(self.values)))]

    def checked_values(self) -> tuple[Any, ...]:
        """The values checked against the scenario or the config before anything runs: a range's
        ends, a normal's mean, every value of a choice or a grid."""
        return self.values[:1] if self.kind == "normal" else self.values

    def describe(self) -> str:
        if self.kind == "uniform":
            return f"uniform on [{self.values[0]:g}, {self.values[1]:g}]"
        if self.kind == "normal":
            return f"normal, mean {self.values[0]:g}, sd {self.values[1]:g}"
        return f"{self.kind} of {', '.join(_fmt_value(v) for v in self.values)}"


def _fmt_value(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


@dataclass(frozen=True)
class CampaignSpec:
    name: str
    base: Scenario
    profiles: tuple[str, ...]
    controllers: tuple[str, ...]
    runs: int
    seed: int
    duration_s: float | None
    config: dict[str, Any]
    vary: tuple[Vary, ...]
    source: str
    text: str

    @property
    def grids(self) -> tuple[Vary, ...]:
        return tuple(v for v in self.vary if not v.random)

    @property
    def draws(self) -> tuple[Vary, ...]:
        return tuple(v for v in self.vary if v.random)

    @property
    def grid_points(self) -> int:
        return math.prod(len(g.values) for g in self.grids)

    @property
    def rows(self) -> int:
        return self.runs * self.grid_points * len(self.profiles) * len(self.controllers)


@dataclass(frozen=True)
class Case:
    """One run of a campaign, all a worker needs: picklable, and the same on any machine."""

    key: str
    run: int
    grid: int
    profile: str
    controller: str
    seed: int
    #: the varied values by dotted key, scenario's and controller config's
    values: dict[str, Any]
    scenario_text: str
    scenario_source: str
    config: dict[str, Any]

    def identity(self) -> dict[str, Any]:
        """The row's own columns, before the metrics."""
        return {"key": self.key, "run": self.run, "grid": self.grid, "profile": self.profile,
                "controller": self.controller, "seed": self.seed, **self.values}


# --- the spec -------------------------------------------------------------------------------


def _where(key: str) -> str:
    return f'vary."{key}"'


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _finite_pair(key: str, kind: str, raw: object, what: str) -> tuple[float, float]:
    if not (isinstance(raw, list) and len(raw) == 2 and all(_is_number(v) for v in raw)
            and all(math.isfinite(v) for v in raw)):
        raise SpecError(f"{_where(key)}: {kind} wants [{what}], two finite numbers, got {raw!r}")
    return float(raw[0]), float(raw[1])


def _scalars(key: str, kind: str, raw: object) -> tuple[Any, ...]:
    """The values of a choice or a grid: a non-empty list of numbers (ints and floats read as
    floats when mixed), strings or booleans, all of one kind."""
    if not isinstance(raw, list) or not raw:
        raise SpecError(f"{_where(key)}: {kind} wants a non-empty list of values, got {raw!r}")
    kinds = {"number" if _is_number(v) else type(v).__name__ for v in raw}
    if not kinds <= {"number", "str", "bool"} or len(kinds) > 1:
        raise SpecError(f"{_where(key)}: {kind} wants values of one kind (numbers, strings or "
                        f"booleans), got {raw!r}")
    if kinds == {"number"}:
        if not all(math.isfinite(v) for v in raw):
            raise SpecError(f"{_where(key)}: {kind} values must be finite, got {raw!r}")
        if any(isinstance(v, float) for v in raw):
            raw = [float(v) for v in raw]
    if len(set(raw)) != len(raw):
        raise SpecError(f"{_where(key)}: {kind} values repeat, got {raw!r}")
    return tuple(raw)


def parse_vary(key: str, table: dict[str, Any]) -> Vary:
    """One ``[vary]`` entry, or a SpecError naming its key."""
    kinds = [k for k in table if k in DISTRIBUTIONS]
    if len(kinds) != 1 or len(table) != 1:
        raise SpecError(f"{_where(key)}: want one of {', '.join(DISTRIBUTIONS)} "
                        f"(e.g. {{ uniform = [0.5, 0.8] }}), got {table!r}")
    kind = kinds[0]
    raw = table[kind]
    if kind == "uniform":
        lo, hi = _finite_pair(key, kind, raw, "low, high")
        if not lo < hi:
            raise SpecError(f"{_where(key)}: uniform wants low < high, got {raw!r}")
        return Vary(key, kind, (lo, hi))
    if kind == "normal":
        mean, sd = _finite_pair(key, kind, raw, "mean, standard deviation")
        if not sd > 0.0:
            raise SpecError(f"{_where(key)}: normal wants a standard deviation > 0, got {raw!r}")
        return Vary(key, kind, (mean, sd))
    return Vary(key, kind, _scalars(key, kind, raw))


def _flat_vary(table: dict[str, Any], prefix: str = "") -> Iterable[tuple[str, dict]]:
    """``[vary]``'s entries by dotted key: a quoted key ("road.friction") and TOML's nested
    tables (road.friction unquoted) alike."""
    for k, v in table.items():
        key = f"{prefix}{k}"
        if not isinstance(v, dict):
            raise SpecError(f"{_where(key)}: want a table like {{ uniform = [low, high] }}, "
                            f"got {v!r}")
        if v and not set(v) & set(DISTRIBUTIONS) and all(isinstance(x, dict)
                                                         for x in v.values()):
            yield from _flat_vary(v, f"{key}.")
        else:
            yield key, v


def _nested(dotted: str, value: Any) -> dict[str, Any]:
    out: Any = value
    for part in reversed(dotted.split(".")):
        out = {part: out}
    return out


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` laid over ``base``, table by table."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def controller_overrides(values: dict[str, Any]) -> dict[str, Any]:
    """The controller config's tables that ``values``' ``controller.*`` keys set."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key.startswith(CONTROLLER_PREFIX):
            out = _merge(out, _nested(key[len(CONTROLLER_PREFIX):], value))
    return out


def scenario_values(values: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in values.items() if not k.startswith(CONTROLLER_PREFIX)}


def case_setup(config: dict[str, Any], values: dict[str, Any],
               profile: str) -> ControllerParams | None:
    """The controller's parameters: the config file's tables and the varied ``controller.*``
    keys laid over ``profile``'s defaults; None (the defaults) when neither sets anything."""
    doc = _merge(config, controller_overrides(values))
    if not doc:
        return None
    return parse_params(tomli_w.dumps(doc), "the controller config", profile=profile)


def _check_vary(v: Vary, base: Scenario, config: dict[str, Any],
                profiles: tuple[str, ...]) -> None:
    """Each value :meth:`Vary.checked_values` gives, set alone, is one the scenario or the
    controller config takes, else a SpecError naming the key."""
    if v.key == SEED_KEY:
        raise SpecError(f"{_where(v.key)}: each run's sensor seed comes from the spec's seed")
    if v.key.startswith(CONTROLLER_PREFIX):
        if v.key.count(".") < 2:
            raise SpecError(f"{_where(v.key)}: want controller.SECTION.KEY (a key of the "
                            "controller config, controller/node/params.py)")
        for value, profile in itertools.product(v.checked_values(), profiles):
            try:
                case_setup(config, {v.key: value}, profile)
            except ParamsError as exc:
                raise SpecError(f"{_where(v.key)} = {_fmt_value(value)} ({profile} profile): "
                                f"{exc}") from None
        return
    table, _, rest = v.key.partition(".")
    if v.key not in VALUE_KEYS and (table not in PLANT_TABLES | {"path"} or not rest):
        tables = ", ".join(sorted(PLANT_TABLES | {"path"}))
        raise SpecError(f"{_where(v.key)}: not a key of the scenario (TABLE.KEY, TABLE one of "
                        f"{tables}; or {', '.join(sorted(VALUE_KEYS))}) or of the controller "
                        "config (controller.SECTION.KEY)")
    for value in v.checked_values():
        try:
            with_values(base, {v.key: value})
        except ScenarioError as exc:
            raise SpecError(f"{_where(v.key)} = {_fmt_value(value)}: {exc}") from None


def _names(doc: dict, key: str, allowed: tuple[str, ...], default: tuple[str, ...]
           ) -> tuple[str, ...]:
    raw = doc.get(key, list(default))
    if (not isinstance(raw, list) or not raw or any(v not in allowed for v in raw)
            or len(set(raw)) != len(raw)):
        raise SpecError(f"{key}: want a list of distinct names out of {', '.join(allowed)}, "
                        f"got {raw!r}")
    return tuple(raw)


def _integer(doc: dict, key: str, default: int, lo: int, hi: int) -> int:
    raw = doc.get(key, default)
    if isinstance(raw, bool) or not isinstance(raw, int) or not lo <= raw <= hi:
        raise SpecError(f"{key}: want an integer in [{lo}, {hi}], got {raw!r}")
    return raw


def _base(raw: object, spec_dir: Path) -> Scenario:
    if not isinstance(raw, str) or not raw:
        raise SpecError(f"base: want a packaged scenario name or a scenario file, got {raw!r}")
    local = spec_dir / raw
    try:
        return load_scenario(str(local) if local.is_file() else raw)
    except ScenarioError as exc:
        raise SpecError(f"base: {exc}") from None


def _config(raw: object, spec_dir: Path, profiles: tuple[str, ...], where: str = "config",
            under: dict[str, Any] | None = None) -> dict[str, Any]:
    """The controller config file ``raw`` (relative to ``spec_dir``) as TOML tables, laid over
    ``under``, checked against every profile; a SpecError starting with ``where``."""
    if raw is None:
        return dict(under or {})
    if not isinstance(raw, str) or not raw:
        raise SpecError(f"{where}: want a controller config file, got {raw!r}")
    path = spec_dir / raw
    try:
        text = path.read_text(encoding="utf-8")
        for profile in profiles:
            parse_params(text, str(path), profile=profile)
        doc = _merge(under or {}, tomllib.loads(text))
        if under:  # the file alone was fine; laid over the spec's config it must be too
            for profile in profiles:
                parse_params(tomli_w.dumps(doc), f"{path} over the spec's config",
                             profile=profile)
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"{where}: {path}: cannot read: {exc}") from None
    except ParamsError as exc:
        raise SpecError(f"{where}: {exc}") from None
    return doc


def with_profile(spec: CampaignSpec, profile: str) -> CampaignSpec:
    """``spec``'s runs of ``profile`` alone (their keys, and so their rows, as in the whole
    campaign); a SpecError starting with ``--profile`` for a profile the spec does not run."""
    if profile not in spec.profiles:
        raise SpecError(f"--profile {profile}: not a profile of the campaign (it runs "
                        f"{', '.join(spec.profiles)})")
    # DIR/spec.toml records the spec as run
    return replace(spec, profiles=(profile,), text=f"# run with --profile {profile}\n{spec.text}")


def with_config(spec: CampaignSpec, path: str) -> CampaignSpec:
    """``spec`` with the controller config file ``path`` laid over its own config (the file's
    keys win; a campaign's runs, and so its resumed directory, are told apart by it), every
    varied key checked again; a SpecError starting with ``--config``."""
    config = _config(path, Path("."), spec.profiles, "--config", spec.config)
    for v in spec.vary:
        try:
            _check_vary(v, spec.base, config, spec.profiles)
        except SpecError as exc:
            raise SpecError(f"--config {path}: {exc}") from None
    return replace(spec, config=config, text=f"# run with --config {path}\n{spec.text}")


def parse_spec(text: str, source: str = "<spec>", spec_dir: Path | None = None) -> CampaignSpec:
    """The campaign of a spec's TOML ``text`` (files it names relative to ``spec_dir``), every
    key checked, or a SpecError naming the first bad one."""
    spec_dir = spec_dir if spec_dir is not None else Path(".")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"not valid TOML: {exc}") from None
    unknown = sorted(set(doc) - SPEC_KEYS)
    if unknown:
        raise SpecError(f"{unknown[0]}: unknown key (known: {', '.join(sorted(SPEC_KEYS))})")
    name = doc.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        raise SpecError(f"name: want a non-empty string, got {name!r}")
    if "base" not in doc:
        raise SpecError("base: required (a packaged scenario name or a scenario file)")
    base = _base(doc["base"], spec_dir)
    profiles = _names(doc, "profiles", PROFILES, ("tubesteer",))
    controllers = _names(doc, "controllers", CONTROLLERS, ("robust",))
    runs = _integer(doc, "runs", 1, 1, MAX_RUNS)
    seed = _integer(doc, "seed", 0, 0, 2**32 - 1)
    duration = doc.get("duration_s")
    if duration is not None:
        if not (_is_number(duration) and 0 < duration <= MAX_DURATION_S):
            raise SpecError(f"duration_s: want a number of seconds, 0 < S <= "
                            f"{MAX_DURATION_S:g}, got {duration!r}")
        duration = float(duration)
        try:
            base = with_values(base, {"duration_s": duration})
        except ScenarioError as exc:
            raise SpecError(f"duration_s: {exc}") from None
    config = _config(doc.get("config"), spec_dir, profiles)
    table = doc.get("vary", {})
    if not isinstance(table, dict):
        raise SpecError(f"vary: want a table of KEY = {{ DISTRIBUTION = ... }}, got {table!r}")
    vary = tuple(parse_vary(key, entry) for key, entry in _flat_vary(table))
    for v in vary:
        _check_vary(v, base, config, profiles)
    spec = CampaignSpec(name, base, profiles, controllers, runs, seed, duration, config, vary,
                        source, text)
    if spec.rows > MAX_ROWS:
        raise SpecError(f"runs: {runs} runs x {spec.grid_points} grid points x "
                        f"{len(profiles)} profiles x {len(controllers)} controllers make "
                        f"{spec.rows} runs, more than {MAX_ROWS}")
    return spec


def packaged_campaigns() -> list[str]:
    """The names of the campaigns packaged in ``hil/campaigns``."""
    return sorted(p.stem for p in _campaign_dir().glob("*.toml"))


def _campaign_dir() -> Path:
    return Path(str(resources.files("hil").joinpath("campaigns")))


def load_spec(path: str | Path) -> CampaignSpec:
    """:func:`parse_spec` of a file, or of a packaged campaign by name (``robustness_paper``);
    the SpecError's message starts with the file's name."""
    p = Path(path)
    if not p.exists() and p.suffix != ".toml" and (_campaign_dir() / f"{p}.toml").exists():
        p = _campaign_dir() / f"{p}.toml"
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(f"{p}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        return parse_spec(text, str(p), p.parent)
    except SpecError as exc:
        raise SpecError(f"{p}: {exc}") from None


# --- the plan -------------------------------------------------------------------------------


def run_draws(spec: CampaignSpec, run: int) -> tuple[int, dict[str, Any]]:
    """Run ``run``'s sensor seed and random values, from ``(spec.seed, run)`` alone."""
    rng = np.random.default_rng([spec.seed, run])
    seed = int(rng.integers(0, 2**31))
    return seed, {v.key: v.draw(rng) for v in spec.draws}


def case_key(scenario: dict[str, Any], values: dict[str, Any], config: dict[str, Any], profile: str,
             controller: str) -> str:
    """The hash of everything that decides a run, the same on any machine and in any session:
    the scenario's TOML as parsed (not its comments, which name its file), the values, the
    controller config, the profile and the controller."""
    doc = {"scenario": scenario, "values": values, "config": config,
           "profile": profile, "controller": controller}
    blob = json.dumps(doc, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def plan(spec: CampaignSpec) -> list[Case]:
    """Every run of the campaign: run by run, grid point by grid point, then profile and
    controller."""
    grid_keys = [g.key for g in spec.grids]
    points = list(itertools.product(*(g.values for g in spec.grids)))
    scenario = tomllib.loads(spec.base.text)
    cases = []
    for run in range(spec.runs):
        seed, drawn = run_draws(spec, run)
        for g, point in enumerate(points):
            values = {**dict(zip(grid_keys, point, strict=True)), **drawn}
            values = {v.key: values[v.key] for v in spec.vary}  # the spec's order
            keyed = {**values, SEED_KEY: seed}
            for profile, controller in itertools.product(spec.profiles, spec.controllers):
                key = case_key(scenario, keyed, spec.config, profile, controller)
                cases.append(Case(key, run, g, profile, controller, seed, values,
                                  spec.base.text, spec.base.source, spec.config))
    return cases
