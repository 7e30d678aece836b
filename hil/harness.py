"""Wire the plant emulator, the controller node and the recorder on one bus, and run.

Lockstep (the default): all three in this process on a private python-can ``virtual`` channel
(with ``preserve_timestamps``, so every frame carries its simulated time). Each 20 ms cycle:

1. the plant simulates up to the cycle time and its frames go on the bus;
2. the controller receives them (each at its bus time stamp) and runs its cycle;
3. its SteeringCommand and ControllerStatus go on the bus and the plant receives them;
4. the recorder, a third handle on the same channel, writes every frame it saw, with the plant's
   ground truth and the controller's internals on their own topics.

Nothing but frames crosses between the nodes, exactly as on a car; the loop only decides who
runs when, which makes a run deterministic (same seed -> same frames) and faster than real time.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
import uuid
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import can
import numpy as np

from controller.law.disturbance import ContinuousDisturbance
from controller.law.mpc_config import PROFILE_TUBES, PROFILES, TubeKind
from controller.law.path_file import format_csv
from controller.node.core import ControllerCore
from controller.node.cycle_record import CycleRecord
from controller.node.identity import design_key
from controller.node.params import ControllerParams, profile_defaults, with_tube
from dbc.bus import open_bus
from dbc.codec import VehicleDatabase, load_database
from dbc.secoc import KEY_BYTES, SecOcSender
from hil.controller_faults import ControllerFaults
from hil.faults import REALTIME_KINDS, FaultInjector
from hil.json_schema import (
    nullable,
    number_array_field,
    number_field,
    object_schema,
    string_field,
)
from hil.mcap_format import seconds_to_ns
from hil.recorder import Recorder
from hil.scenario import Scenario, ScenarioError, as_shadow
from hil.truth import on_path, project_poses
from plant_emulator.eps_states import ActuatorMode
from plant_emulator.ground_truth import GroundTruth
from plant_emulator.node import PlantNode

CONTROLLERS = ("robust", "conventional")
DISTURBANCE_READINGS = ("per_sample", "continuous")
TRUTH_TOPIC = "/plant/truth"
INTERNALS_TOPIC = "/controller/internals"

INTERNALS_SCHEMA = object_schema(
    "ControllerInternals", "The controller node's view of one 20 ms cycle.",
    {
        "time_s": nullable(number_field("time of the cycle", "s")),
        "mode": string_field("ControllerMode"),
        "reason": string_field("FaultReason"),
        "enabled": number_field("SteerEnable of the command (0/1)"),
        "command_rad": number_field("SteerAngleCmd sent, after the limiter", "rad"),
        "requested_rad": nullable(number_field("request before the limiter", "rad")),
        "measured_rad": nullable(number_field("measured road-wheel angle", "rad")),
        "dead_time_s": nullable(number_field("actuator dead time compensated (the online "
                                             "estimate)", "s")),
        "pose_latency_s": nullable(number_field("the pose's latency the poses are taken with "
                                                "(the belief, then the online estimate)", "s")),
        "heading_bias_rad": nullable(number_field("the pose heading's bias taken off every "
                                                  "heading (the online estimate)", "rad")),
        "understeer_gradient_rad_per_mps2": nullable(number_field(
            "the car's understeer gradient, the online estimate (the model's wheel angle is "
            "scaled to it)", "rad/(m/s^2)")),
        "model_understeer_gradient_rad_per_mps2": nullable(number_field(
            "the understeer gradient of the car the law's model is of (moved towards the "
            "estimate)", "rad/(m/s^2)")),
        "model_yaw_inertia_kgm2": nullable(number_field(
            "the yaw inertia of the car the law's model is of (moved towards the estimate)",
            "kg m^2")),
        "feedback_rad": nullable(number_field("tube MPC law, eq. 25", "rad")),
        "preview_rad": nullable(number_field("multi-point preview, eq. 33", "rad")),
        "speed_mps": nullable(number_field("measured speed", "m/s")),
        "curvature_1pm": nullable(number_field("path curvature at the car", "1/m")),
        "estimate": nullable(number_array_field("x_hat = [e_y, de_y, e_psi, de_psi]")),
        "covariance_diag": nullable(number_array_field("diag P of x_hat")),
        "disturbance_mps2": nullable(number_field("estimated disturbance (offset-free)", "m/s^2")),
        "solver_status": string_field("QP outcome"),
        "fallback": number_field("1 when the fallback plan was used"),
        "iterations": number_field("solver iterations"),
        "solve_time_s": nullable(number_field("solver solve time", "s")),
        "wall_time_s": nullable(number_field("update + solve wall time", "s")),
        "active": number_array_field("active: e_y, e_psi, a_y, input, rate, applied rate, "
                                     "terminal"),
        "slack": nullable(number_array_field("slack: e_y m, e_psi rad, a_y m/s^2, rate rad, "
                                             "terminal")),
        "tube_margin": nullable(number_array_field("support of the tube: e_y m, e_psi rad, "
                                                   "a_y m/s^2, steering rad")),
        "nominal_inputs": nullable(number_array_field("nominal plan dd_0..dd_N-1", "rad")),
    }, required=["mode", "reason", "enabled", "command_rad"])
TRUTH_FIELDS = [f for f in GroundTruth.__dataclass_fields__]
TRUTH_SCHEMA = object_schema(
    "PlantTruth", "The plant emulator's true state (never on the vehicle bus).",
    {name: (number_field(name) if name != "engaged" else number_field("engaged (0/1)"))
     for name in TRUTH_FIELDS})


def robust_tubes(profile: str) -> tuple[str, ...]:
    """The tubes of ``profile``'s robust controller, its default first
    (:data:`controller.law.mpc_config.PROFILE_TUBES` less NONE, the conventional MPC)."""
    return tuple(k.value for k in PROFILE_TUBES[profile] if k is not TubeKind.NONE)


class RunSpecError(ValueError):
    """A :class:`RunSpec` field that cannot be used: ``field`` names it, ``reason`` says why."""

    def __init__(self, field_name: str, reason: str) -> None:
        super().__init__(f"{field_name}: {reason}")
        self.field = field_name
        self.reason = reason


@dataclass(frozen=True)
class RunSpec:
    """Which controller runs a scenario.

    ``tube`` is the robust controller's (one of :func:`robust_tubes`; None: the profile's
    default); the conventional controller has none. ``disturbance`` (paper profile only) is
    how Table 1's W is read: "per_sample" (EQUATIONS.md's decision: a box added every 20 ms) or
    "continuous" (a bound on w(t) of eq. 12, about 50x smaller per sample). None picks
    per_sample, except for the rigorous tube, which does not exist for the per-sample box on
    this car (``python -m controller tube --tube rigorous`` says why). A field that does not
    apply raises :class:`RunSpecError` rather than being dropped.
    """

    controller: str = "robust"
    tube: str | None = None
    disturbance: str | None = None
    profile: str = "tubesteer"
    #: the controller in the shadow of the driver (:func:`driven_scenario`): it never steers
    shadow: bool = False

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise RunSpecError("controller", f"expected one of {', '.join(CONTROLLERS)}, got "
                                             f"{self.controller!r}")
        if self.profile not in PROFILES:
            raise RunSpecError("profile", f"expected one of {', '.join(PROFILES)}, got "
                                          f"{self.profile!r}")
        if self.tube is not None:
            if self.controller == "conventional":
                raise RunSpecError("tube", f"{self.tube}: the conventional controller has no "
                                           "tube (it is the same QP without tightening)")
            tubes = robust_tubes(self.profile)
            if self.tube not in tubes:
                raise RunSpecError("tube", f"{self.tube}: not a tube of the {self.profile} "
                                           f"profile (one of {', '.join(tubes)})")
        if self.disturbance is not None:
            if self.disturbance not in DISTURBANCE_READINGS:
                raise RunSpecError("disturbance", f"{self.disturbance}: expected one of "
                                                  f"{', '.join(DISTURBANCE_READINGS)}")
            if self.profile != "paper":
                raise RunSpecError("disturbance", f"{self.disturbance}: only the paper profile "
                                                  f"reads Table 1's W; the {self.profile} "
                                                  "profile has its own W (--profile paper)")

    @property
    def disturbance_reading(self) -> str:
        if self.disturbance is not None:
            return self.disturbance
        return "continuous" if self.tube_kind is TubeKind.RIGOROUS else "per_sample"

    @property
    def tube_kind(self) -> TubeKind:
        if self.controller == "conventional":
            return TubeKind.NONE
        return TubeKind(self.tube or robust_tubes(self.profile)[0])

    @property
    def label(self) -> str:
        name = ("conventional" if self.controller == "conventional"
                else f"robust-{self.tube_kind.value}")
        suffix = "-shadow" if self.shadow else ""
        if self.profile == "tubesteer":
            return f"tubesteer-{name}{suffix}"
        default = "continuous" if self.tube_kind is TubeKind.RIGOROUS else "per_sample"
        return (name if self.disturbance_reading == default
                else f"{name}-w-{self.disturbance}") + suffix

    @property
    def run_id(self) -> str:
        """The label with the profile always in front: a directory name unique per profile and
        controller ("paper-conventional", "tubesteer-robust-probabilistic", ...)."""
        label = self.label
        return label if label.startswith(f"{self.profile}-") else f"{self.profile}-{label}"


@dataclass
class RunData:
    """Everything a run produced, in memory, for the report and the plots."""

    scenario: Scenario
    spec: RunSpec
    truth: list[GroundTruth] = field(default_factory=list)
    cycles: list[CycleRecord] = field(default_factory=list)
    frames_sent: int = 0
    frames_recorded: int = 0
    controller_rejections: dict[str, int] = field(default_factory=dict)
    #: the run's SecOC key (dbc.secoc), to read its frames as its nodes did; None without one
    key: bytes | None = field(default=None, repr=False)
    plant_rejections: dict[str, int] = field(default_factory=dict)
    controller_counts: dict[str, int] = field(default_factory=dict)
    recording: Path | None = None
    #: a lockstep run without a recording: every frame the recorder's handle saw, kept in
    #: memory for the report (which judges the commands as sent on the bus)
    frames: list[can.Message] = field(default_factory=list)
    #: real-time runs: the controller process's per-cycle rows (CycleRecord.as_dict)
    internals: list[dict[str, Any]] = field(default_factory=list)
    #: the controller's parameters (:func:`controller_setup`), its steering limits among them
    setup: ControllerParams | None = None


def controller_setup(scenario: Scenario, spec: RunSpec,
                     base: ControllerParams | None = None) -> ControllerParams:
    """The controller's parameters for one run: ``base`` (a config file's, or the profile's
    defaults) with the spec's tube (and, for the paper profile, its reading of W and the
    scenario's offset-free request, which adds to the file's)."""
    base = base or profile_defaults(spec.profile)
    if base.profile != spec.profile:
        base = replace(base, mpc=replace(base.mpc, profile=spec.profile))
    base = with_tube(base, spec.tube_kind)
    if spec.shadow:
        base = replace(base, node=replace(base.node, shadow=True))
    if spec.profile == "tubesteer":
        return base
    if spec.disturbance_reading == "continuous":
        base = replace(base, disturbance=ContinuousDisturbance())
    estimator = replace(base.estimator, disturbance_state=scenario.offset_free
                        or base.estimator.disturbance_state)
    node = replace(base.node, offset_free=scenario.offset_free or base.node.offset_free)
    return replace(base, estimator=estimator, node=node)


#: the metadata record that holds the run's reference path (``csv``: controller.law.path's
#: CSV format, the file a real-time controller reads)
PATH_METADATA = "path"


def add_run_metadata(recorder: Recorder, scenario: Scenario) -> None:
    """The metadata records every recording of a run has: the scenario (``name``, ``source``,
    its ``toml``) and the reference path (:data:`PATH_METADATA`, ``csv``)."""
    recorder.add_metadata("scenario", {"name": scenario.name, "source": scenario.source,
                                       "toml": scenario.text})
    recorder.add_metadata(PATH_METADATA, {"csv": format_csv(scenario.path)})


class LockstepBusError(RuntimeError):
    """A frame sent in a lockstep step did not come back from the bus in time."""


#: how long a lockstep step waits for a frame it sent to arrive at the other end [s]
LOCKSTEP_RECEIVE_TIMEOUT_S = 2.0


def _exchange(sent: list[can.Message], bus: can.BusABC,
              timeout_s: float = LOCKSTEP_RECEIVE_TIMEOUT_S) -> list[can.Message]:
    """The frames ``sent`` in this step as ``bus`` receives them, every one of them before the
    step goes on (a real bus delivers them later than the send returns), each stamped with its
    send time: the lockstep clock's, not the receiver's, so the run is the same on any bus.
    A bus keeps each sender's order, and a step's frames come from one sender."""
    out = []
    deadline = time.monotonic() + timeout_s
    for frame in sent:
        msg = bus.recv(timeout=max(0.0, deadline - time.monotonic()))
        if msg is None:
            raise LockstepBusError(f"{len(out)} of the {len(sent)} frames sent in a step came "
                                   f"back from the bus within {timeout_s:g} s")
        if msg.arbitration_id != frame.arbitration_id or bytes(msg.data) != bytes(frame.data):
            raise LockstepBusError(f"the bus delivered 0x{msg.arbitration_id:X} where "
                                   f"0x{frame.arbitration_id:X} was sent: another sender is on "
                                   "it (a lockstep run needs a bus of its own)")
        msg.timestamp = frame.timestamp
        out.append(msg)
    return out


class DesignMemo:
    """The offline designs this process has built, by configuration (its design key), so that
    a process making many runs (a campaign's worker) builds each (configuration, speed point)
    once: a run takes what is known and builds only the speed points it still lacks. At most
    ``max_configurations`` are kept, the least recently used dropped."""

    def __init__(self, max_configurations: int = 8) -> None:
        self.max_configurations = max_configurations
        self._designs: OrderedDict[str, dict] = OrderedDict()
        self.built = self.reused = 0

    def prepare(self, ctrl: ControllerCore, speeds_mps: list[float]) -> None:
        key = design_key(ctrl.setup)
        known = self._designs.get(key)
        if known:
            ctrl.law.add_designs(known)
            self._designs.move_to_end(key)
        before = len(ctrl.law.designs)
        ctrl.prepare(speeds_mps)  # builds only the speed points it was not given
        new = len(ctrl.law.designs) - before
        if not new:
            self.reused += 1
            return
        self.built += new
        self._designs[key] = dict(ctrl.law.designs)
        self._designs.move_to_end(key)
        while len(self._designs) > self.max_configurations:
            self._designs.popitem(last=False)


def driven_scenario(scenario: Scenario, spec: RunSpec) -> Scenario:
    """The scenario as ``spec`` runs it: for a shadow run, driven by the driver along the path
    (:func:`hil.scenario.as_shadow`), else as it is."""
    return as_shadow(scenario) if spec.shadow else scenario


def lockstep_key(scenario: Scenario, spec: RunSpec) -> bytes:
    """The SecOC key of a lockstep run (dbc.secoc): the EPS follows the controller's commands
    authenticated with it, a forger without it is refused. Its own for each run, and made from
    what the run is (scenario, sensor seed, controller), so that a run repeats frame for frame,
    MACs included; nothing outside this process ever holds it. Real-time runs, whose nodes read
    it from a file, get a random key (hil.realtime)."""
    identity = f"tubesteer lockstep|{scenario.name}|{scenario.plant.sensors.seed}|{spec.run_id}"
    return hashlib.sha256(identity.encode()).digest()[:KEY_BYTES]


def run_lockstep(scenario: Scenario, spec: RunSpec, out_dir: Path | None = None, *,
                 setup: ControllerParams | None = None, db: VehicleDatabase | None = None,
                 period_s: float = 0.02, bus: str | None = None,
                 designs: DesignMemo | None = None) -> RunData:
    """Run one scenario with one controller; record to ``out_dir/traffic.mcap`` if given.

    Plant, controller and recorder run in this process, one 20 ms step after another, each
    with a bus of its own on ``bus`` (a spec for :func:`dbc.bus.open_bus`; default: a virtual
    bus of this run alone): every frame goes through the bus and is received by the other
    node and, when recording, by the recorder before the step goes on, stamped with the
    lockstep time (without a recording, ``data.frames`` keeps the frames the nodes took). The
    same seed gives the same frames and metrics on any bus; ``socketcan:vcan0`` takes them
    through the kernel. Nothing else may send on that bus during the run. ``designs``: take
    the offline design from (and add it to) this memo rather than building it anew."""
    db = db or load_database()
    realtime_only = sorted({f.kind for f in scenario.faults if f.kind in REALTIME_KINDS})
    if realtime_only:
        raise ScenarioError(f"{scenario.name}: the fault {', '.join(realtime_only)} needs a "
                            f"real-time run (hil run --bus SPEC --realtime)")
    scenario = driven_scenario(scenario, spec)
    setup = controller_setup(scenario, spec, setup)
    key = lockstep_key(scenario, spec)
    plant = PlantNode(scenario.plant, db, key=key)
    injector = FaultInjector(scenario.faults, db, key=key) if scenario.faults else None
    ctrl = ControllerCore(scenario.path, setup, db, authentication=SecOcSender(key))
    inside = ControllerFaults(scenario.faults, ctrl) if scenario.faults else None
    if designs is None:
        ctrl.prepare([scenario.speed_mps])
    else:
        designs.prepare(ctrl, [scenario.speed_mps])
    data = RunData(scenario, spec, setup=setup, key=key)
    bus_spec = bus or f"virtual:hil-{uuid.uuid4().hex},preserve_timestamps=true"
    recorder = None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        data.recording = out_dir / "traffic.mcap"
        # the lockstep clock starts at 0 s; the recording carries the moment the run started
        # (to the millisecond), so that it and a log converted from it have a real date
        recorder = Recorder(data.recording, db,
                            time_origin_ns=time.time_ns() // 1_000_000 * 1_000_000)
        recorder.add_topic(TRUTH_TOPIC, "PlantTruth", TRUTH_SCHEMA)
        recorder.add_topic(INTERNALS_TOPIC, "ControllerInternals", INTERNALS_SCHEMA)
        add_run_metadata(recorder, scenario)
        recorder.add_metadata("run", {"controller": spec.controller, "tube": spec.tube_kind.value,
                                      "profile": spec.profile, "mode": "lockstep", "bus": bus_spec,
                                      "shadow": str(spec.shadow).lower()})
        recorder.add_metadata("parameters", {"setup": json.dumps(asdict(setup), default=str)})
        recorder.add_metadata("version", {"tubesteer": _version()})
    try:
        with contextlib.ExitStack() as stack:
            try:
                plant_bus, ctrl_bus = (stack.enter_context(open_bus(bus_spec)) for _ in range(2))
                # the recorder's own bus only when there is a recorder: without one, the frames
                # kept are the ones the nodes took off the bus (the same frames, once each)
                rec_bus = (stack.enter_context(open_bus(bus_spec)) if recorder is not None
                           else None)
                # a third sender's own bus only when there is one: every bus a frame is sent
                # on hands a copy of it to each of the others
                intruder_bus = (stack.enter_context(open_bus(bus_spec))
                                if injector is not None else plant_bus)
            except (ValueError, OSError, ImportError, can.CanError) as exc:
                raise LockstepBusError(f"cannot open the bus: {exc}") from exc
            t = 0.0
            frames = plant.advance(t)
            n_cycles = round(scenario.duration_s / period_s)
            for k in range(n_cycles + 1):
                t = k * period_s
                if k:
                    frames = plant.advance(t)
                foreign: list[can.Message] = []
                if injector is not None:
                    frames = injector.plant_frames(frames, t)
                    # a third sender's frames, in time order with the plant's, as a bus
                    # would carry them: both nodes and the recorder hear them
                    foreign = injector.intruder_frames(t - period_s, t)
                    frames = sorted(frames + foreign, key=lambda f: f.timestamp)
                intruder = {id(f) for f in foreign}
                for f in frames:
                    (intruder_bus if id(f) in intruder else plant_bus).send(f)
                data.frames_sent += len(frames)
                heard = _exchange(frames, ctrl_bus)
                seen = heard if rec_bus is None else _exchange(frames, rec_bus)
                for msg in heard:
                    ctrl.on_frame(msg, msg.timestamp)
                for msg in _exchange(foreign, plant_bus):
                    plant.on_frame(msg, msg.timestamp)
                if inside is not None:
                    inside.before_cycle(t)
                out = ctrl.cycle(t)
                if injector is not None:
                    out = injector.controller_frames(out, t)
                for f in out:
                    ctrl_bus.send(f)
                data.frames_sent += len(out)
                taken = _exchange(out, plant_bus)
                seen = seen + (taken if rec_bus is None else _exchange(out, rec_bus))
                for msg in taken:
                    plant.on_frame(msg, msg.timestamp)
                data.frames_recorded += len(seen)
                truth = plant.pop_truth_samples()
                data.truth.extend(truth)
                assert ctrl.last_record is not None
                data.cycles.append(ctrl.last_record)
                if recorder is None:
                    data.frames.extend(seen)
                else:
                    for msg in seen:
                        recorder.on_message_received(msg)
                    for sample in truth:
                        row = asdict(sample)
                        row["engaged"] = int(row["engaged"])
                        recorder.write(TRUTH_TOPIC, seconds_to_ns(sample.time_s), row)
                    recorder.write(INTERNALS_TOPIC, seconds_to_ns(t),
                                   ctrl.last_record.as_dict())
    finally:
        if recorder is not None:
            recorder.close()
    data.controller_rejections = dict(ctrl.monitor.rejected)
    data.plant_rejections = dict(plant.rejections())
    data.controller_counts = dict(ctrl.counts)
    return data


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("tubesteer")
    except PackageNotFoundError:
        return "unknown"


def truth_arrays(data: RunData) -> dict[str, np.ndarray]:
    """The ground truth as arrays, with the true path errors, arc length, curvature and off-end
    flag against the reference (:func:`hil.truth.project_poses`)."""
    cols = {name: np.array([getattr(s, name) for s in data.truth], dtype=float)
            for name in ("time_s", "x_m", "y_m", "yaw_rad", "lat_accel_mps2",
                         "steer_angle_rad", "engaged", "actuator_state")}
    cols.update(project_poses(data.scenario.path, cols["x_m"], cols["y_m"], cols["yaw_rad"]))
    return cols


def judged_mask(data: RunData, truth: dict[str, np.ndarray]) -> np.ndarray:
    """The samples a run is judged on: engaged, on the reference path
    (:func:`hil.truth.on_path`: after its start, more than 1 m before its end, not past it), and
    not given back to the driver: once the EPS has followed the controller, the samples where
    it stands Ready again (the controller released the wheel, after a driver's takeover or a
    fault) are the driver's steering, not the controller's tracking. A shadow run judges the
    driver's tracking, on the path alone."""
    on = on_path(data.scenario.path, truth["s_m"], truth["off_end"])
    if data.spec.shadow:
        return on  # the driver's own tracking: the controller only watches
    ready = truth["actuator_state"] == ActuatorMode.READY
    followed = np.cumsum(truth["actuator_state"] == ActuatorMode.ACTIVE) > 0
    return on & (truth["engaged"] > 0.5) & ~(ready & followed)
