"""Controller parameter files (TOML) into the frozen dataclasses of the controller.

Every section and key is optional; what is left out keeps its default. A key that is not known,
a value of the wrong type, or a value the dataclass refuses (a negative mass, a speed grid
starting at or below 0 m/s, ...) gives a :class:`ParamsError` naming the file and the field, as
``vehicle.mass_kg``. The format::

    [vehicle]                 # controller.law.model.VehicleParams (per-tyre stiffness)
    mass_kg = 1412.0
    cornering_stiffness_front_npr = 60000.0

    [disturbance]             # exactly one of the three ways to give W
    per_sample = [0.03, 0.01, 0.02, 0.01]   # box added each sample [m, m/s, rad, rad/s]
    # continuous = [...]                    # bound on w(t) of eq. 12 [m/s, m/s^2, rad/s, rad/s^2]
    # [disturbance.parameter_ranges]        # eq. 16: ParameterRanges fields plus
    # state_halfwidth = [...]               #   the (dx, dd) box of the bound
    # input_halfwidth_rad = 0.1

    [mpc]                     # controller.law.mpc.MpcConfig scalar fields
    horizon = 4
    tube = "paper"            # paper | rigorous | none
    solver = "daqp"           # daqp | osqp
    [mpc.bounds]              # ConstraintBounds
    [mpc.weights]             # CostWeights
    [mpc.osqp]                # OsqpSettings
    [mpc.grid]                # SpeedGrid

    [estimator]               # controller.law.estimator.EstimatorParams
    [pose_latency]            # controller.law.pose_latency_estimate.PoseLatencyEstimateConfig
    [heading_bias]            # controller.law.heading_bias_estimate.HeadingBiasEstimateConfig
    [preview]                 # controller.law.preview.PreviewParams
    [blend]                   # controller.law.preview.SteeringBlend (eq. 36)
    [limits]                  # controller.law.limiter.SteeringLimits
    [node]                    # controller.node.modes.NodeConfig (timing, supervision)
    [actuator]                # controller.law.actuator_model.ActuatorModel (tubesteer)
    [lookahead]               # controller.law.lookahead_config.LookaheadConfig (tubesteer)

``[mpc] profile`` ("tubesteer", the default, or "paper") chooses the MPC and the defaults the
other keys are laid over (:func:`profile_defaults`).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import tomli_w

from controller.law.actuator_model import ActuatorModel
from controller.law.disturbance import (
    ContinuousDisturbance,
    Disturbance,
    DisturbanceBox,
    ParameterRangeDisturbance,
    ParameterRanges,
)
from controller.law.estimator_params import EstimatorParams
from controller.law.heading_bias_estimate import HeadingBiasEstimateConfig
from controller.law.limiter import SteeringLimits
from controller.law.lookahead_config import MAX_HORIZON, LookaheadConfig
from controller.law.model import VehicleParams
from controller.law.mpc_config import PROFILE_TUBES, MpcConfig, TubeKind
from controller.law.pose_latency_estimate import PoseLatencyEstimateConfig
from controller.law.preview import PreviewParams, SteeringBlend
from controller.node.authentication import SecOcParams
from controller.node.modes import NodeConfig


class ParamsError(ValueError):
    """A parameter file is malformed or holds an impossible value; the message names the field."""


@dataclass(frozen=True)
class ControllerParams:
    """Everything a controller node is built from, and a parameter file sets: the car, the
    disturbance set W, the MPC, the estimator and its estimates of the pose's latency and of
    its heading's bias, the preview and its blend, the final limiter's limits, the node's
    supervision and the files of its command authentication."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    disturbance: Disturbance = field(default_factory=DisturbanceBox)
    mpc: MpcConfig = field(default_factory=MpcConfig)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    pose_latency: PoseLatencyEstimateConfig = field(default_factory=PoseLatencyEstimateConfig)
    heading_bias: HeadingBiasEstimateConfig = field(default_factory=HeadingBiasEstimateConfig)
    preview: PreviewParams = field(default_factory=PreviewParams)
    blend: SteeringBlend = field(default_factory=SteeringBlend)
    limits: SteeringLimits = field(default_factory=SteeringLimits)
    node: NodeConfig = field(default_factory=NodeConfig)
    actuator: ActuatorModel = field(default_factory=ActuatorModel)
    lookahead: LookaheadConfig = field(default_factory=LookaheadConfig)
    secoc: SecOcParams = field(default_factory=SecOcParams)

    @property
    def profile(self) -> str:
        """``tubesteer`` or ``paper`` (``[mpc] profile``)."""
        return self.mpc.profile

    def __post_init__(self) -> None:
        # one control period everywhere: the limiter's step, the loop and the QP's model
        periods = {"limits.sample_time_s": self.limits.sample_time_s,
                   "node.sample_time_s": self.node.sample_time_s,
                   "mpc.sample_time_s": self.mpc.sample_time_s,
                   "lookahead.sample_time_s": self.lookahead.sample_time_s}
        if max(periods.values()) - min(periods.values()) > 1e-12:
            raise ValueError("the control period must be the same everywhere, got "
                             + ", ".join(f"{k} = {v}" for k, v in periods.items()))
        # one model of the car's yaw in the filter and the MPC: a filter whose heading rate
        # follows the road's yaw rate and an MPC whose does not (or the other way) disagree
        # about every curve's entry (the paper profile's MPC is not [lookahead]'s)
        if (self.profile == "tubesteer" and self.lookahead.road_yaw_acceleration
                != self.estimator.road_yaw_acceleration):
            raise ValueError(f"lookahead.road_yaw_acceleration "
                             f"({str(self.lookahead.road_yaw_acceleration).lower()}) and "
                             f"estimator.road_yaw_acceleration "
                             f"({str(self.estimator.road_yaw_acceleration).lower()}) must agree")
        if self.estimator.road_yaw_acceleration and self.profile == "paper":
            raise ValueError("estimator.road_yaw_acceleration: the paper profile's MPC has the "
                             "paper's constant-curvature model (the tubesteer profile has both)")
        estimate = self.lookahead.dead_time
        if estimate.enabled and self.actuator.dead_time_s > estimate.max_dead_time_s:
            raise ValueError(f"actuator.dead_time_s ({self.actuator.dead_time_s!r} s) is beyond "
                             f"lookahead.dead_time.max_dead_time_s "
                             f"({estimate.max_dead_time_s!r} s), the longest the estimate "
                             f"considers")
        latency = self.pose_latency
        if latency.enabled and self.estimator.pose_latency_s > latency.max_latency_s:
            raise ValueError(f"estimator.pose_latency_s ({self.estimator.pose_latency_s!r} s) "
                             f"is beyond pose_latency.max_latency_s "
                             f"({latency.max_latency_s!r} s), the longest the estimate "
                             f"considers")
        # the paper MPC's own check has no upper bound: N = 100000 asked for 5.7 GB before
        # the bus was opened; both profiles' horizons share the tubesteer MPC's bound
        if self.mpc.horizon > MAX_HORIZON:
            raise ValueError(f"mpc.horizon must be an integer in [1, {MAX_HORIZON}], "
                             f"got {self.mpc.horizon!r}")


#: The tubesteer profile's estimator: two disturbance states, the tyres' force mismatch (which
#: the accelerometer feels: its LatAccel is fused, see TUBESTEER_NODE) and the bank's gravity
#: (which it does not), both entering the prediction and its a_y constraint. The tyres' random
#: walk is faster than the bank's: their mismatch changes with the lateral acceleration, as
#: fast as the car corners, the bank with the road. The gyro is fused on the gate's edge after
#: 3 in a row beyond it (30 ms): at the friction limit the linear yaw model is wrong for a
#: second and more, and a hard gate locks the gyro out for as long.
TUBESTEER_ESTIMATOR = EstimatorParams(disturbance_state=True, bank_state=True,
                                      disturbance_random_walk_mps2_per_sqrt_s=0.5,
                                      soft_gate_after=3, road_yaw_acceleration=True)
#: The tubesteer profile's node: the accelerometer fused, for the tyres' disturbance.
TUBESTEER_NODE = NodeConfig(fuse_lateral_acceleration=True)
#: The tubesteer profile learns the pose's latency while the car drives.
TUBESTEER_POSE_LATENCY = PoseLatencyEstimateConfig(enabled=True)
#: The tubesteer profile learns the pose heading's bias while the car drives.
TUBESTEER_HEADING_BIAS = HeadingBiasEstimateConfig(enabled=True)


def profile_defaults(profile: str = "tubesteer") -> ControllerParams:
    """The defaults of a controller profile: ``tubesteer`` (the default of every command line)
    or ``paper`` (SAE 2019-01-0693 as published, the dataclasses' own defaults)."""
    if profile == "paper":
        return ControllerParams()
    if profile == "tubesteer":
        return ControllerParams(mpc=MpcConfig(profile="tubesteer"),
                                estimator=TUBESTEER_ESTIMATOR, node=TUBESTEER_NODE,
                                pose_latency=TUBESTEER_POSE_LATENCY,
                                heading_bias=TUBESTEER_HEADING_BIAS)
    raise ParamsError(f"mpc.profile: expected one of tubesteer, paper, got {profile!r}")


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _convert(value: object, annotation: object, where: str) -> object:
    """``value`` from TOML as the dataclass field type ``annotation``, or a ParamsError."""
    origin = typing.get_origin(annotation)
    if annotation is float:
        if not _is_number(value):
            raise ParamsError(f"{where}: expected a number, got {value!r}")
        try:
            number = float(value)
        except OverflowError:  # TOML's integers are 64-bit, tomllib's are not
            raise ParamsError(f"{where}: out of range, got an integer of "
                              f"{len(str(abs(value)))} digits") from None
        if not math.isfinite(number):
            raise ParamsError(f"{where}: must be finite, got {value!r}")
        return number
    if annotation is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ParamsError(f"{where}: expected an integer, got {value!r}")
        return value
    if annotation is bool:
        if not isinstance(value, bool):
            raise ParamsError(f"{where}: expected true or false, got {value!r}")
        return value
    if annotation is str:
        if not isinstance(value, str):
            raise ParamsError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        try:
            return annotation(value)
        except ValueError:
            choices = ", ".join(repr(m.value) for m in annotation)
            raise ParamsError(f"{where}: expected one of {choices}, got {value!r}") from None
    if origin is tuple:
        args = typing.get_args(annotation)
        if len(args) == 2 and args[1] is Ellipsis:  # tuple[X, ...]: any length
            if not isinstance(value, list):
                raise ParamsError(f"{where}: expected a list, got {value!r}")
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if not isinstance(value, list):
            raise ParamsError(f"{where}: expected a list of {len(args)} numbers, got {value!r}")
        if len(value) != len(args):
            raise ParamsError(f"{where}: expected {len(args)} entries, got {len(value)}")
        return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in
                     enumerate(zip(value, args, strict=True)))
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ParamsError(f"{where}: expected a table, got {value!r}")
        return _build(annotation, value, where)
    if origin in (typing.Union, types.UnionType):
        raise ParamsError(f"{where}: cannot be set in a parameter file")
    raise ParamsError(f"{where}: unsupported field type {annotation!r}")


def _build(cls: type, table: dict, where: str, base: object | None = None) -> object:
    """``cls`` from a TOML table; the keys left out keep ``base``'s values (or the defaults)."""
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    for key in table:
        if key not in known:
            names = ", ".join(sorted(known))
            raise ParamsError(f"{where}.{key}: unknown key (known: {names})")
    kwargs = {}
    for k, v in table.items():
        sub_base = getattr(base, k) if base is not None else None
        if dataclasses.is_dataclass(hints[k]) and isinstance(v, dict):
            kwargs[k] = _build(hints[k], v, f"{where}.{k}", sub_base)
        else:
            kwargs[k] = _convert(v, hints[k], f"{where}.{k}")
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except ValueError as exc:
        raise ParamsError(f"{where}: {exc}") from None


def _disturbance(table: dict) -> Disturbance:
    ways = [k for k in ("per_sample", "continuous", "parameter_ranges") if k in table]
    unknown = set(table) - {"per_sample", "continuous", "parameter_ranges"}
    if unknown:
        raise ParamsError(f"disturbance.{sorted(unknown)[0]}: unknown key (known: continuous, "
                          "parameter_ranges, per_sample)")
    if len(ways) > 1:
        raise ParamsError(f"disturbance: give one of per_sample, continuous, parameter_ranges, "
                          f"not {', '.join(ways)}")
    if not ways:
        return DisturbanceBox()
    way = ways[0]
    box = tuple[float, float, float, float]
    if way in ("per_sample", "continuous"):
        where = f"disturbance.{way}"
        values = _convert(table[way], box, where)
        try:
            return DisturbanceBox(values) if way == "per_sample" else ContinuousDisturbance(values)
        except ValueError as exc:
            raise ParamsError(f"{where}: {exc}") from None
    where = "disturbance.parameter_ranges"
    sub = dict(table[way]) if isinstance(table[way], dict) else None
    if sub is None:
        raise ParamsError(f"{where}: expected a table")
    for key in ("state_halfwidth", "input_halfwidth_rad"):
        if key not in sub:
            raise ParamsError(f"{where}.{key}: required")
    state = _convert(sub.pop("state_halfwidth"), box, f"{where}.state_halfwidth")
    inputs = _convert(sub.pop("input_halfwidth_rad"), float, f"{where}.input_halfwidth_rad")
    ranges = _build(ParameterRanges, sub, where)
    try:
        return ParameterRangeDisturbance(ranges, state, inputs)
    except ValueError as exc:
        raise ParamsError(f"{where}: {exc}") from None


def parse_params(text: str, source: str = "<string>", *,
                 profile: str | None = None) -> ControllerParams:
    """Parameters from TOML text; ``source`` names it in error messages. ``profile`` overrides
    the text's ``[mpc] profile``: the text is then laid over that profile's defaults."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ParamsError(f"{source}: malformed TOML: {exc}") from None
    except RecursionError:
        raise ParamsError(f"{source}: malformed TOML: arrays or tables nested too deep") from None
    known = {f.name for f in dataclasses.fields(ControllerParams)}
    unknown = set(data) - known
    if unknown:
        raise ParamsError(f"{source}: {sorted(unknown)[0]}: unknown section "
                          f"(known: {', '.join(sorted(known))})")
    try:
        for name in data:
            if not isinstance(data[name], dict):
                raise ParamsError(f"{name}: expected a table, got {data[name]!r}")
        named = data.get("mpc", {}).get("profile", "tubesteer")
        if not isinstance(named, str):
            raise ParamsError(f"mpc.profile: expected a string, got {named!r}")
        base = profile_defaults(named if profile is None else profile)
        if profile is not None:
            profile_defaults(named)  # the file's own profile must still be one
            if "mpc" in data:
                data["mpc"] = {**data["mpc"], "profile": profile}
        hints = typing.get_type_hints(ControllerParams)
        parts = {name: _build(hints[name], table, name, getattr(base, name))
                 for name, table in data.items() if name != "disturbance"}
        if "disturbance" in data:
            parts["disturbance"] = _disturbance(data["disturbance"])
        return dataclasses.replace(base, **parts)
    except ParamsError as exc:
        raise ParamsError(f"{source}: {exc}") from None
    except ValueError as exc:
        raise ParamsError(f"{source}: {exc}") from None


def load_params(path: str | Path, *, profile: str | None = None) -> ControllerParams:
    """Parameters from a TOML file (see the module docstring for the format); ``profile`` as
    in :func:`parse_params`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ParamsError(f"{path}: cannot read: {exc}") from None
    return parse_params(text, str(path), profile=profile)


def with_tube(params: ControllerParams, tube: str | TubeKind | None) -> ControllerParams:
    """``params`` with the tube of its profile's MPC set to ``tube`` (None: unchanged), one of
    :data:`controller.law.mpc_config.PROFILE_TUBES` of its profile (``none`` is the
    conventional MPC); another gives a ParamsError that starts ``tube KIND:``."""
    if tube is None:
        return params
    kind = TubeKind(tube)
    tubes = PROFILE_TUBES[params.profile]
    if kind not in tubes:
        raise ParamsError(f"tube {kind.value}: not a tube of the {params.profile} profile "
                          f"(one of {', '.join(k.value for k in tubes)})")
    if params.profile == "tubesteer":
        return dataclasses.replace(params, lookahead=dataclasses.replace(params.lookahead,
                                                                         tube=kind))
    return dataclasses.replace(params, mpc=dataclasses.replace(params.mpc, tube=kind))


def _dump_value(value: object, annotation: object, where: str) -> object:
    """A field's value as the TOML value :func:`_convert` reads back."""
    if isinstance(value, enum.Enum):
        return value.value
    if dataclasses.is_dataclass(annotation):
        return _dump_table(annotation, value, where)
    if isinstance(value, tuple):
        return [_dump_value(v, type(v), f"{where}[{i}]") for i, v in enumerate(value)]
    return value


def _dump_table(cls: type, obj: object, where: str, default: object | None = None) -> dict:
    """The init fields of the dataclass ``obj`` as a TOML table (``default``: the same
    dataclass of the profile, passed down to the nested tables)."""
    hints = typing.get_type_hints(cls)
    table: dict[str, object] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        value, annotation = getattr(obj, f.name), hints[f.name]
        sub_default = getattr(default, f.name) if default is not None else None
        if dataclasses.is_dataclass(annotation):
            table[f.name] = _dump_table(annotation, value, f"{where}.{f.name}", sub_default)
        else:
            table[f.name] = _dump_value(value, annotation, f"{where}.{f.name}")
    return table


def _dump_disturbance(w: Disturbance) -> dict:
    if isinstance(w, DisturbanceBox):
        return {"per_sample": list(w.halfwidth)}
    if isinstance(w, ContinuousDisturbance):
        return {"continuous": list(w.rate_halfwidth)}
    if isinstance(w, ParameterRangeDisturbance):
        ranges = _dump_table(ParameterRanges, w.ranges, "disturbance.parameter_ranges")
        return {"parameter_ranges": {**ranges, "state_halfwidth": list(w.state_halfwidth),
                                     "input_halfwidth_rad": w.input_halfwidth_rad}}
    raise ParamsError(f"disturbance: cannot write a {type(w).__name__}")


def dump_params(params: ControllerParams) -> str:
    """``params`` as a complete parameter file, the inverse of :func:`parse_params`:
    ``parse_params(dump_params(p)) == p``. Every field is written (tuples as lists, enums by
    their value, W as the one ``[disturbance]`` key that gives it), with ``[mpc] profile``
    first among the MPC's keys."""
    base = profile_defaults(params.profile)
    hints = typing.get_type_hints(ControllerParams)
    doc: dict[str, object] = {}
    for f in dataclasses.fields(ControllerParams):
        if f.name == "disturbance":
            doc[f.name] = _dump_disturbance(params.disturbance)
        else:
            doc[f.name] = _dump_table(hints[f.name], getattr(params, f.name), f.name,
                                      getattr(base, f.name))
    mpc = doc["mpc"]
    assert isinstance(mpc, dict)
    doc["mpc"] = {"profile": mpc.pop("profile"), **mpc}
    return tomli_w.dumps(doc)
