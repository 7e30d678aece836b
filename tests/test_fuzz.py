"""Fuzzing in CI: hostile frames into both nodes' receive paths, hostile config and path files.

Frames. At least :data:`MIN_FRAMES` (100,000) random and mutated frames per run, counted, go
into the controller's core (:class:`ControllerCore`, the tubesteer profile, engaged by a
scripted car) and the plant's node (:class:`PlantNode`, the EPS, engaged by its driver and fed
a legitimate controller's commands). Hypothesis draws each example's plan (which attacks, in
which order, and a seed) with a fixed derandomised seed; a numpy generator seeded from the
plan makes the bulk of the frames. The attacks: random ids (standard and extended, known and
unknown) with DLC 0-8 and random bytes; bit flips in valid frames, detected by the CRC or
re-protected with a valid CRC (a sender that corrupts before protecting: these reach the
counter, range and value checks); valid frames resized; every payload signal at its range
edges and at its raw extremes, with a counter that fits; in-range values with the counter
after the last one on the bus (spoofing); forged commands at the EPS's rate and angle edges, a
released frame far off followed by an enabled one there, ramps at one time stamp; replays of
old frames; bursts of up to 376 frames at one time stamp; remote, error and CAN FD frames;
bus time stamps that are not the arrival time; silence, a clock stepped back, NaN times.

After every controller cycle: both frames decode with valid CRC and counter; |SteerAngleCmd|
<= 25 deg on the 2e-5 rad grid; the step from the previous command is at most the limiter's
quantised bound for the time since that command was sent (261 quanta per 20 ms, fewer for an
earlier send); nothing reached the core's exception barrier (``frame_errors``,
``internal_errors``). For the plant, on every frame: no exception, and an accepted command is
within 25 deg, within 15 deg/s x the time since the previous accepted command, and within two
steps of the wheel when the EPS was not following; a refused frame changes no command. On
every advance: the wheel within its end stop and its motor's rate; with an ideal EPS (no dead
time, no lag: the wheel as fast as the motor lets it follow), while following commands the
wheel moves towards the command and never past it, at most 15 deg/s x time plus one catch-up
(:data:`CATCH_UP_RAD`), and while not following it only moves towards the centre. The EPSs:
the default, the ideal one, one taking commands within 1 deg only, one whose rack sticks.

Files. Controller parameter files and the plant tables of a scenario, mutated one field at a
time from the complete valid files (wrong types, non-finite, out of range, unknown keys, a
table made a value) or edited as text (malformed TOML): refused with one message naming the
field, or accepted; a refused one through the command lines (``python -m controller run`` and
``tube``, ``python -m hil run --config``, ``python -m plant_emulator run --scenario``): exit 2
and that one line. Path CSV files likewise (any field, line order, header, encoding, not
UTF-8): a ValueError naming the file and line and, from ``controller run``, exit 2; or a path
whose every array is finite.

Time: about 25 s on one core (the two frame tests about 8 s each).
"""

from __future__ import annotations

import contextlib
import io
import itertools
import math
import string
import tomllib
from collections import Counter, deque
from dataclasses import dataclass, field, replace
from pathlib import Path

import can
import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st
from node_script import CarState, ScriptedSender, car_on_path

from controller.law.limiter import SteeringLimits
from controller.law.path import ReferencePath
from controller.law.path_file import format_csv, load_csv
from controller.node.core import ControllerCore
from controller.node.modes import Mode
from controller.node.params import ParamsError, dump_params, parse_params, profile_defaults
from dbc.codec import (
    SECOC_REJECTIONS,
    Decoded,
    Receiver,
    RejectReason,
    Sender,
    load_database,
)
from dbc.e2e import COUNTER_MODULUS, e2e_p01_crc
from dbc.secoc import SECOC_SIGNALS
from plant_emulator.actuator import ActuatorFaultMode, ActuatorParams
from plant_emulator.config import (
    DriverParams,
    PlantConfig,
    PlantConfigError,
    load_plant_config,
    plant_config_from_dict,
)
from plant_emulator.driver import DriverEvent
from plant_emulator.eps_states import ActuatorMode, CommandRejection
from plant_emulator.node import PlantNode

DB = load_database()
SPECS = {spec.name: spec for spec in DB.messages}
KNOWN_IDS = sorted(spec.frame_id for spec in DB.messages)
CAR_MESSAGES = ("VehicleDynamics", "SteeringStatus", "PosePosition", "PoseHeading",
                "DriverRequest")
LIMITS = SteeringLimits()
Q = LIMITS.quantum_rad
T = LIMITS.sample_time_s
RATE = math.radians(15.0)
MAX_ANGLE = math.radians(25.0)
#: hostile frames per run (the issue's count): each fuzz example repeats its plan until it has
#: fed its budget, so the count does not hang on what the examples happen to draw
MIN_FRAMES = 100_000
CONTROLLER_EXAMPLES, CONTROLLER_BUDGET = 20, 2_600
PLANT_EXAMPLES, PLANT_BUDGET = 16, 3_200
MIN_CONTROLLER_FRAMES = CONTROLLER_EXAMPLES * CONTROLLER_BUDGET
MIN_PLANT_FRAMES = PLANT_EXAMPLES * PLANT_BUDGET
assert MIN_CONTROLLER_FRAMES + MIN_PLANT_FRAMES >= MIN_FRAMES
#: what each fuzz test fed, for the total
TALLY: dict[str, Counter] = {}
#: derandomised (the same examples every run), and no shrinking: a failure prints its seed and
#: plan, which replay it exactly, rather than minutes spent making it smaller
FUZZ = settings(derandomize=True, database=None, deadline=None, print_blob=True,
                phases=(Phase.explicit, Phase.generate),
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ---- hostile frames --------------------------------------------------------------------------

def _frame(arbitration_id: int, data: bytes, ts: float, *, dlc: int | None = None,
           **flags: bool) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data,
                       dlc=len(data) if dlc is None else dlc, timestamp=ts,
                       is_extended_id=flags.pop("is_extended_id", False), **flags)


def _protect(name: str, data: bytearray) -> bytes:
    """``data`` with a valid E2E CRC for message ``name``."""
    data[0] = e2e_p01_crc(SPECS[name].data_id, bytes(data[1:]))
    return bytes(data)


@dataclass(frozen=True)
class _RawSignal:
    name: str
    start: int
    length: int
    signed: bool
    edges: tuple[int, ...]  # the DBC range's ends, one past them, the raw extremes, 0


def _raw_signals(name: str) -> tuple[_RawSignal, ...]:
    out = []
    for s in DB.cantools.get_message_by_name(name).signals:
        if s.name in ("E2E_CRC", "E2E_Counter"):
            continue
        lo_raw, hi_raw = round(s.minimum / s.scale), round(s.maximum / s.scale)
        lo_type = -(1 << (s.length - 1)) if s.is_signed else 0
        hi_type = (1 << (s.length - 1)) - 1 if s.is_signed else (1 << s.length) - 1
        edges = {lo_raw, hi_raw, lo_raw - 1, hi_raw + 1, lo_raw + 1, hi_raw - 1, lo_type,
                 hi_type, 0, 1, -1}
        out.append(_RawSignal(s.name, s.start, s.length, s.is_signed,
                              tuple(sorted(e for e in edges if lo_type <= e <= hi_type))))
    return tuple(out)


RAW_SIGNALS = {spec.name: _raw_signals(spec.name) for spec in DB.messages}


def _pack_raw(name: str, raw: dict[str, int], counter: int) -> bytes:
    """The 8 bytes of ``name`` with these raw (unscaled) payload values, the counter and a
    valid CRC (Intel byte order: bit ``start`` of the little-endian 64-bit word)."""
    word = (counter & 0xF) << 8
    for sig in RAW_SIGNALS[name]:
        # a SecOC field left out is zero: a frame of a sender without the key
        value = raw.get(sig.name, 0) if sig.name in SECOC_SIGNALS else raw[sig.name]
        word |= (value & ((1 << sig.length) - 1)) << sig.start
    return _protect(name, bytearray(word.to_bytes(8, "little")))


class Hostile:
    """Random and mutated frames, from one seeded generator."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def pick(self, options):
        return options[int(self.rng.integers(len(options)))]

    def random_frame(self, ts: float) -> can.Message:
        """Any id (a known one half the time; extended one time in ten), DLC 0-8, random bytes;
        the DLC and the data length disagree one time in ten."""
        r = self.rng
        extended = r.random() < 0.1
        if extended:
            arb = int(r.integers(0, 1 << 29)) if r.random() < 0.5 else self.pick(KNOWN_IDS)
        else:
            arb = self.pick(KNOWN_IDS) if r.random() < 0.5 else int(r.integers(0, 0x800))
        size = int(r.integers(0, 9))
        data = r.bytes(size)
        dlc = int(r.integers(0, 9)) if r.random() < 0.1 else size
        return _frame(arb, data, ts, dlc=dlc, is_extended_id=extended)

    def flipped(self, base: can.Message, ts: float, name: str | None) -> can.Message:
        """``base`` with 1-4 bits flipped (CRC and counter bits included); re-protected with a
        valid CRC half the time when ``name`` (its message) is given."""
        data = bytearray(base.data)
        if not data:
            return self.random_frame(ts)
        for _ in range(int(self.rng.integers(1, 5))):
            bit = int(self.rng.integers(0, 8 * len(data)))
            data[bit // 8] ^= 1 << (bit % 8)
        if name is not None and len(data) == 8 and self.rng.random() < 0.5:
            _protect(name, data)
        return _frame(base.arbitration_id, bytes(data), ts)

    def resized(self, base: can.Message, ts: float) -> can.Message:
        """``base`` cut or padded to another length 0-8, its DLC following or not."""
        size = int(self.rng.integers(0, 9))
        data = (bytes(base.data) + self.rng.bytes(8))[:size]
        dlc = size if self.rng.random() < 0.7 else int(self.rng.integers(0, 9))
        return _frame(base.arbitration_id, data, ts, dlc=dlc)

    def edge(self, name: str, counter: int, ts: float) -> can.Message:
        """Every payload signal at one of its range edges or raw extremes; a valid CRC."""
        raw = {s.name: self.pick(s.edges) for s in RAW_SIGNALS[name]}
        return _frame(SPECS[name].frame_id, _pack_raw(name, raw, counter), ts)

    def in_range(self, name: str, counter: int, ts: float) -> can.Message:
        """Random raw values within the DBC's ranges (edges included); a valid CRC."""
        raw = {}
        for s in RAW_SIGNALS[name]:
            lo, hi = s.edges[0], s.edges[-1]
            inner = [e for e in s.edges if e not in (lo, hi)] or [lo]
            lo, hi = min(inner), max(inner)
            raw[s.name] = int(self.rng.integers(lo, hi + 1))
        return _frame(SPECS[name].frame_id, _pack_raw(name, raw, counter), ts)

    def not_data(self, base: can.Message, ts: float) -> can.Message:
        """A remote, error or CAN FD frame with ``base``'s id."""
        kind = int(self.rng.integers(3))
        if kind == 0:
            return _frame(base.arbitration_id, b"", ts, dlc=int(self.rng.integers(0, 9)),
                          is_remote_frame=True)
        if kind == 1:
            return _frame(0, b"", ts, is_error_frame=True)
        return _frame(base.arbitration_id, self.rng.bytes(int(self.pick([8, 12, 16, 64]))), ts,
                      is_fd=True)

    def counter(self, next_counter: int) -> int:
        """The counter of a spoofed frame: the one after the last seen on the bus most of the
        time, else one that jumps or repeats."""
        if self.rng.random() < 0.7:
            return next_counter
        return int(self.rng.integers(COUNTER_MODULUS))


# ---- the controller ------------------------------------------------------------------------

# the hostile frames' driver engages from the first frame (the start latch: tests/test_node.py)
SETUP = replace(profile_defaults(), node=replace(profile_defaults().node,
                                                engage_needs_release=False))
SPEED_MPS = 15.0
S0_M = 20.0
_X = np.arange(0.0, 600.5, 0.5)
PATH = ReferencePath.from_points(_X, np.zeros_like(_X))
CONTROLLER_KINDS = ("traffic", "random", "flip", "resize", "edge", "spoof", "replay", "burst",
                    "not_data", "silence", "rewind", "nan_time", "stamps")


def max_step_quanta(elapsed_s: float) -> int:
    """The limiter's quantised rate bound (controller/law/limiter.py), restated: the largest
    whole number of quanta within 15 deg/s x min(elapsed, one sample); 0 for a negative or
    non-finite elapsed time."""
    if not (math.isfinite(elapsed_s) and elapsed_s >= 0.0):
        return 0
    allowed = LIMITS.max_rate_radps * min(elapsed_s, T)
    k = math.floor(allowed / Q)
    while k > 0 and k * Q > allowed:
        k -= 1
    return k


@dataclass
class CommandCheck:
    """Every SteeringCommand against the limits, on the harness's real time line."""

    rx: Receiver = field(default_factory=lambda: Receiver(DB))
    last_quanta: int | None = None
    last_sent_s: float = math.nan
    at_rate_bound: int = 0
    commands: int = 0

    def check(self, frames: list[can.Message], step_s: float) -> int:
        decoded = [self.rx.check(f) for f in frames]
        assert all(isinstance(d, Decoded) for d in decoded), decoded
        names = [d.name for d in decoded]
        assert names in (["SteeringCommand", "ControllerStatus"], ["SteeringCommand"],
                         ["SteeringCommand", "ControllerStatus", "ControllerInfo"]), names
        angle = decoded[0].values["SteerAngleCmd"]
        quanta = round(angle / Q)
        assert abs(angle - quanta * Q) < 1e-12, angle
        assert abs(quanta) <= LIMITS.max_angle_quanta and abs(angle) <= MAX_ANGLE, angle
        if self.last_quanta is not None:
            bound = max_step_quanta(step_s - self.last_sent_s)
            step = abs(quanta - self.last_quanta)
            assert step <= bound, (f"{step} quanta in {step_s - self.last_sent_s:.6f} s, "
                                   f"limit {bound} (at {step_s:.4f} s)")
            self.at_rate_bound += int(step == bound > 0)
        self.last_quanta = quanta
        self.commands += 1
        return int(decoded[0].values["SteerEnable"])


class ControllerFuzz:
    """A core driven by a scripted car on its 10 ms schedule, cycles every 20 ms, and hostile
    frames in between; "real" time is the harness's, the core's clock may step back."""

    def __init__(self, seed: int) -> None:
        self.core = ControllerCore(PATH, SETUP, DB)
        self.car = ScriptedSender(DB, position_noise_m=0.003, heading_noise_rad=0.0003,
                                  seed=seed)
        self.hostile = Hostile(np.random.default_rng(seed))
        self.check = CommandCheck()
        self.car_state: dict[str, object] = {}
        self.tick = 0  # the car's next 10 ms tick
        self.steps = 0  # the next cycle's number (at 20 ms x steps + 2 ms)
        self.now_s = 0.0  # real time
        self.offset_s = 0.0  # the core's clock - real time (negative after a step back)
        self.history: deque[can.Message] = deque(maxlen=400)
        self.counts: Counter = Counter()
        self.modes: set[Mode] = set()
        self.nan_send = False  # the next cycle's send time is NaN
        self.last_counter: dict[int, int] = {}  # the last counter seen of each id

    # time and the scripted car
    def clock(self, real_s: float) -> float:
        return real_s + self.offset_s

    def car_frames(self, skip: bool = False) -> list[can.Message]:
        t = self.tick * 0.01
        s = S0_M + (SPEED_MPS * t) % (PATH.length_m - 2 * S0_M)
        car: CarState = car_on_path(PATH, s, SPEED_MPS, **self.car_state)
        frames = self.car.tick(self.tick * 10, car)
        self.tick += 1
        self.history.extend(frames)
        return [] if skip else frames

    def feed(self, msg: can.Message, real_s: float, hostile: bool = True) -> None:
        if len(msg.data) >= 2 and not msg.is_extended_id:  # what a spoofer sees on the bus
            self.last_counter[msg.arbitration_id] = msg.data[1] & 0xF
        if not hostile:
            self.core.on_frame(msg, self.clock(real_s))
            self.counts["genuine"] += 1
            return
        refused = self.core.monitor.rejected.total()
        self.core.on_frame(msg, self.clock(real_s))
        self.counts["hostile"] += 1
        # past every check of the codec, into the core's handlers
        self.counts["hostile_accepted"] += int(self.core.monitor.rejected.total() == refused)

    def run_to(self, until_s: float, events: list[tuple[float, str]] = (),
               silent: bool = False) -> None:
        """Real time to ``until_s``: the car's ticks (none if ``silent``), a cycle 2 ms after
        each 20 ms (after the pose), and the hostile ``events`` (time, attack) at their times,
        each frame made as it is sent (a spoofer sees the bus up to then)."""
        events = sorted(events, key=lambda e: e[0])
        i = 0
        while True:
            tick_s, step_s = self.tick * 0.01, self.steps * 0.02 + 0.002
            nxt = min(tick_s, step_s)
            while i < len(events) and events[i][0] <= min(nxt, until_s):
                self.now_s = max(self.now_s, events[i][0])
                self.feed(self._attack_frame(events[i][1], self.now_s), self.now_s)
                i += 1
            if nxt > until_s:
                break
            self.now_s = max(self.now_s, nxt)
            if step_s < tick_s:
                self.cycle()
            else:
                for f in self.car_frames(skip=silent):
                    self.feed(f, self.now_s, hostile=False)
        self.now_s = max(self.now_s, until_s)

    def cycle(self) -> None:
        """One cycle at the real time ``now_s`` (stepped at the last tick + 2 ms)."""
        step_real = self.now_s
        self.steps += 1
        frames = self.core.step(self.clock(step_real))
        sent_real = step_real + 0.0002
        if self.nan_send:
            self.core.mark_sent(math.nan)  # a send time that is not a number
            self.nan_send = False
        else:
            self.core.mark_sent(self.clock(sent_real))
        frames += self.core.finish(self.clock(step_real))
        enabled = self.check.check(frames, step_real)
        self.check.last_sent_s = sent_real
        self.now_s = sent_real  # what arrives next arrives after the send
        record = self.core.last_record
        assert record is not None and bool(enabled) == record.mode.steering
        self.modes.add(record.mode)
        assert self.core.counts["frame_errors"] == 0, "a frame reached the core's barrier"
        assert self.core.counts["internal_errors"] == 0, "a cycle reached the core's barrier"

    # the attacks
    def calm(self) -> None:
        """A quiet, engaged car for a while."""
        self.car_state = {}
        self.run_to(self.now_s + 0.2)

    def act(self, kind: str, size: int) -> None:
        h, r = self.hostile, self.hostile.rng
        n = size * int(r.integers(12, 48))  # frames of this attack
        span_s = float(r.choice([0.0, 0.001, 0.005, 0.02, 0.06]))  # over how long
        times = self.now_s + np.sort(r.random(n)) * span_s
        if kind == "traffic":
            self.car_state = self._car_state(r)
            self.run_to(self.now_s + 0.01 * int(r.integers(3, 25)))
            return
        if kind == "silence":
            self.run_to(self.now_s + 0.01 * int(r.integers(1, 35)), silent=True)
            return
        if kind == "rewind":  # the core's clock steps back by up to a second
            self.offset_s -= float(r.choice([1e-6, 0.001, 0.015, 0.3, 1.0]))
            self.run_to(self.now_s + 0.05)
            return
        if kind == "nan_time":
            frame = self.history[-1] if self.history else h.random_frame(0.0)
            self.core.on_frame(frame, float(r.choice([math.nan, math.inf, -math.inf])))
            self.counts["hostile"] += 1
            self.nan_send = bool(r.random() < 0.5)
            self.run_to(self.now_s + 0.03)
            return
        if kind == "burst":  # all at one time stamp
            times[:] = self.now_s
        self.run_to(self.now_s + span_s, [(t, kind) for t in times.tolist()])

    def _attack_frame(self, kind: str, ts: float) -> can.Message:
        h, r = self.hostile, self.hostile.rng
        if kind == "burst":
            kind = h.pick(("flip", "edge", "spoof", "replay", "random"))
        name = h.pick(CAR_MESSAGES) if r.random() < 0.9 else h.pick(
            ("SteeringCommand", "ControllerStatus"))
        base = self.history[-1 - int(r.integers(min(8, len(self.history))))] if \
            self.history else h.random_frame(ts)
        if kind == "random":
            return h.random_frame(ts)
        if kind == "flip":
            spec = DB.spec_by_id(base.arbitration_id)
            return h.flipped(base, ts, spec.name if spec else None)
        if kind == "resize":
            return h.resized(base, ts)
        if kind == "not_data":
            return h.not_data(base, ts)
        seen = self.last_counter.get(SPECS[name].frame_id, 0)
        counter = h.counter((seen + 1) % COUNTER_MODULUS)
        if kind == "edge":
            return h.edge(name, counter, ts)
        if kind == "spoof":
            return h.in_range(name, counter, ts)
        if kind == "replay":
            old = self.history[int(r.integers(len(self.history)))] if self.history else base
            return _frame(old.arbitration_id, bytes(old.data), ts)
        assert kind == "stamps"  # a frame whose bus time stamp is not the arrival time
        msg = h.in_range(name, counter, ts)
        msg.timestamp = float(r.choice([math.nan, math.inf, -1e9, 1e9, ts - 1.0, ts + 1.0]))
        return msg

    @staticmethod
    def _car_state(r: np.random.Generator) -> dict[str, object]:
        """The car's next state: mostly engaged and quiet, sometimes the driver releases (so
        that a latched fault clears) or the car reports trouble."""
        state: dict[str, object] = {}
        if r.random() < 0.25:
            state["engage"] = False
        if r.random() < 0.2:
            state["steer_angle_rad"] = float(r.uniform(-0.6, 0.6))
        if r.random() < 0.15:
            state["actuator_state"] = int(r.integers(0, 6))
        if r.random() < 0.15:
            state["pose_status"] = int(r.integers(0, 3))
        if r.random() < 0.2:
            state["lateral_offset_m"] = float(r.uniform(-3.0, 3.0))
        return state


#: the attacks that only let time pass (or set the scene): run on a plan's first pass only
TIME_ONLY = frozenset({"traffic", "silence", "rewind", "commands"})


def _run_plan(fuzz: ControllerFuzz | PlantFuzz, plan: list[tuple[str, int]],
              budget: int) -> None:
    """The plan's attacks in turn, again and again (the scene-setting ones the first time
    only), a quiet spell after one in five, until ``budget`` hostile frames are fed."""
    passes = itertools.chain([[*plan, ("burst", 8)]], itertools.repeat(
        [a for a in plan if a[0] not in TIME_ONLY] + [("burst", 8)]))
    for kind, size in itertools.chain.from_iterable(passes):
        if fuzz.counts["hostile"] >= budget:
            break
        fuzz.act(kind, size)
        if fuzz.hostile.rng.random() < 0.2:
            fuzz.calm()
    fuzz.calm()


def _engage(fuzz: ControllerFuzz) -> None:
    fuzz.run_to(0.6)
    assert fuzz.core.mode.mode is Mode.ACTIVE, fuzz.core.mode


@settings(FUZZ, max_examples=CONTROLLER_EXAMPLES)
@given(seed=st.integers(0, 2**32 - 1),
       plan=st.lists(st.tuples(st.sampled_from(CONTROLLER_KINDS), st.integers(1, 8)),
                     min_size=25, max_size=50))
def test_hostile_frames_never_break_the_controller_nor_its_limits(seed, plan):
    fuzz = ControllerFuzz(seed)
    _engage(fuzz)
    _run_plan(fuzz, plan, CONTROLLER_BUDGET)
    tally = TALLY.setdefault("controller", Counter())
    tally.update(fuzz.counts)
    tally["commands"] += fuzz.check.commands
    tally["at_rate_bound"] += fuzz.check.at_rate_bound
    tally.update(f"mode_{m.name}" for m in fuzz.modes)
    tally.update({f"rejected_{k}": v for k, v in fuzz.core.monitor.rejected.items()})


def _tally(kind: str) -> Counter:
    """The tally of the node's fuzz test, running that test first if this process has not
    (a tally test run on its own, -k): a count never skips for want of its data."""
    if kind not in TALLY:
        {"controller": test_hostile_frames_never_break_the_controller_nor_its_limits,
         "plant": test_hostile_frames_never_make_the_eps_exceed_its_limits}[kind]()
    return TALLY[kind]


def test_the_controller_fuzz_fed_enough_frames_and_reached_every_check():
    """The fuzz test above's tally (run here if it has not run in this process): the frame
    count, and that the attacks got past each of the codec's checks and into every mode."""
    tally = _tally("controller")
    assert tally["hostile"] >= MIN_CONTROLLER_FRAMES, tally
    assert tally["hostile_accepted"] >= 0.05 * tally["hostile"], tally
    for reason in RejectReason:
        if reason not in SECOC_REJECTIONS:  # the controller authenticates nothing it receives
            assert tally[f"rejected_{reason.value}"] > 0, (reason, tally)
    for mode in Mode:
        if mode is not Mode.SHADOW:  # a shadow node's own (tests/test_node.py)
            assert tally[f"mode_{mode.name}"] > 0, (mode, tally)
    assert tally["at_rate_bound"] > 0  # the rate check is exact, not vacuous


# ---- the plant (the EPS) -------------------------------------------------------------------

#: the EPS's own limits (plant_emulator.actuator defaults) and its float tolerance
EPS = ActuatorParams()
EPS_TOL_RAD = 1e-9
#: the EPSs fuzzed: the default; an ideal one whose wheel follows a command as fast as its motor
#: can (no dead time, no lag: the worst case for wheel motion); one that takes commands within
#: 1 deg only (the controller's reach both ways); one whose rack sticks at 3 s
EPS_VARIANTS = {
    "default": EPS,
    "ideal": replace(EPS, dead_time_s=0.0, time_constant_s=0.0),
    "narrow": replace(EPS, command_angle_limit_rad=math.radians(1.0)),
    "stuck": replace(EPS, fault=ActuatorFaultMode.STUCK, fault_at_s=3.0),
}
#: while the ideal EPS follows commands, the wheel moves at most RATE x time plus this: the
#: command in force may lead RATE x time by one catch-up (a frame up to command_timeout_s after
#: the last accepted one moves RATE x that time at once), the wheel may trail the command by as
#: much (that catch-up, or the two steps from the wheel an engaging command may take), and 2 T
#: covers the plant's 1 ms steps; the rule itself: test_plant_eps_acceptance.py
CATCH_UP_RAD = RATE * (2 * EPS.command_timeout_s + 2 * T)
PLANT_KINDS = ("commands", "random", "flip", "resize", "edge", "spoof", "replay", "burst",
               "not_data", "release", "silence", "late", "ramp_burst")


class PlantFuzz:
    """A plant node engaged by its driver, a legitimate controller sending limited commands
    every 20 ms, and hostile frames in between, on the plant's own (monotonic) clock."""

    def __init__(self, seed: int, variant: str, disengage_at_s: float | None,
                 grab_at_s: float | None = None) -> None:
        self.eps = EPS_VARIANTS[variant]
        self.ideal = variant == "ideal"
        # the driver's hard pull, past the EPS's own override, for 0.3 s
        grab = () if grab_at_s is None else (DriverEvent(
            grab_at_s, 0.3, steer_torque_nm=1.5 * self.eps.driver_override_torque_nm),)
        self.node = PlantNode(PlantConfig(
            actuator=self.eps, driver=DriverParams(engage_at_s=0.05,
                                                   disengage_at_s=disengage_at_s,
                                                   events=grab)))
        self.hostile = Hostile(np.random.default_rng(seed))
        self.tx = Sender(DB)  # the legitimate controller
        self.target_q = 0  # where it wants the wheel [quanta]
        self.last_sent_q = 0
        self.resync = 0  # cycles of released frames at the wheel before engaging again
        self.ramp_q = 0  # a ramp burst's last frame [quanta]
        self.released_q: int | None = None  # a released frame's angle, for the next to take
        self.clock_s = 0.0
        self.next_command_s = 0.06
        self.history: deque[can.Message] = deque(maxlen=200)
        self.last_counter = 0
        self.counts: Counter = Counter()
        self.truth = self.node.ground_truth()
        self.accepted: tuple[float, float] | None = None  # the last accepted (angle, time)
        self.stretch: tuple[float, float] | None = None  # ideal EPS following: min w - R t, ...
        self.wheel_t = (0.0, self.truth.steer_angle_loop_rad, self.node.mode)

    # time
    def advance(self, t_s: float) -> None:
        self.clock_s = max(self.clock_s, t_s)
        if self.node.time_s + self.node.config.step_s <= self.clock_s + 1e-12:
            command = self.truth.command_angle_rad
            self.node.advance(self.clock_s)
            self.truth = self.node.ground_truth()
            self.observe(command)

    def _hands_on(self, t_s: float) -> bool:
        """Whether the driver's torque moves the wheel at ``t_s`` [s] (through the dead time)."""
        late = self.eps.dead_time_s + 0.01
        return any(e.at_s <= t_s < e.at_s + e.duration_s + late
                   for e in self.node.config.driver.events)

    def observe(self, command_rad: float | None = None) -> None:
        """The wheel after the node moved on (following ``command_rad`` if given): within its
        end stop and its motor's rate; for the ideal EPS, towards the command it follows and
        never past it, and within the rate of the commands (:data:`CATCH_UP_RAD`)."""
        t, w, mode = self.node.time_s, self.truth.steer_angle_loop_rad, self.node.mode
        t0, w0, mode0 = self.wheel_t
        assert abs(w) <= self.eps.angle_limit_rad + 1e-12, (t, w)
        assert abs(w - w0) <= self.eps.rate_limit_radps * (t - t0) + 1e-12, (t0, w0, t, w)
        self.wheel_t = (t, w, mode)
        if not self.ideal:
            return
        if command_rad is not None and mode is mode0 is ActuatorMode.ACTIVE:
            lo, hi = sorted((w0, command_rad))
            assert lo - 1e-12 <= w <= hi + 1e-12, (t0, w0, t, w, command_rad)
        if mode is not ActuatorMode.ACTIVE:
            self.stretch = None
            if mode0 is not ActuatorMode.ACTIVE and not self._hands_on(t):
                # not following: only towards the centre (unless the driver's hands move it)
                assert abs(w) <= abs(w0) + 1e-12, (t0, w0, t, w, mode)
            return
        up, down = w - RATE * t, -w - RATE * t
        if self.stretch is not None:
            lo_up, lo_down = self.stretch
            assert up - lo_up <= CATCH_UP_RAD and down - lo_down <= CATCH_UP_RAD, (
                f"the wheel moved faster than {math.degrees(RATE):g} deg/s while following, "
                f"at {t:.3f} s: {math.degrees(max(up - lo_up, down - lo_down)):.3f} deg over")
            self.counts["wheel_checks_following"] += 1
            up, down = min(up, lo_up), min(down, lo_down)
        self.stretch = (up, down)

    # frames
    def feed(self, msg: can.Message, hostile: bool = True) -> str:
        """Hand ``msg`` to the node now; check what it did with it."""
        before, mode = self.truth, self.node.mode
        now = self.clock_s
        verdict = self.node.on_frame(msg, now)
        self.counts["hostile" if hostile else "genuine"] += 1
        self.counts[f"verdict_{verdict.outcome}"] += 1
        if self.node.is_command(msg) and len(msg.data) >= 2:
            self.last_counter = msg.data[1] & 0xF
        self.truth = after = self.node.ground_truth()
        if verdict.outcome != "accepted":
            assert verdict.outcome in ("released", "rejected", "ignored"), verdict
            assert after.command_angle_rad == before.command_angle_rad, verdict
            if self.node.mode is not mode:
                self.observe()
            return verdict.outcome
        angle = after.command_angle_rad
        assert self.node.mode is ActuatorMode.ACTIVE
        assert abs(angle) <= self.eps.command_angle_limit_rad + EPS_TOL_RAD, angle
        if self.accepted is not None:
            last, last_s = self.accepted
            elapsed = max(0.0, now - last_s)
            assert abs(angle - last) <= RATE * elapsed + EPS_TOL_RAD, (
                f"accepted {angle:.6f} rad {elapsed:.6f} s after {last:.6f} rad at {now:.4f} s")
            following = mode is ActuatorMode.ACTIVE and elapsed <= \
                self.eps.command_timeout_s + 1e-9
        else:
            following = False
        if not following:  # from where the wheel is
            wheel = before.steer_angle_loop_rad
            assert abs(angle - wheel) <= RATE * 2 * T + EPS_TOL_RAD, (angle, wheel, now)
        self.accepted = (angle, now)
        self.counts["accepted_hostile" if hostile else "accepted_genuine"] += 1
        self.observe()
        return verdict.outcome

    def _target(self) -> int:
        """Where the legitimate controller wants the wheel [quanta]: anywhere, or at the
        angle limit (where a forged frame a quantum further tests the EPS's own limit)."""
        top = LIMITS.max_angle_quanta
        if self.hostile.rng.random() < 0.4:
            return int(self.hostile.pick((-top, top)))
        return int(self.hostile.rng.integers(-top, top + 1))

    def command(self) -> None:
        """The legitimate controller's frame of this cycle: its target through its own
        limiter; after a refusal, two released cycles at the wheel, then again from there."""
        r = self.hostile.rng
        if r.random() < 0.05:
            self.target_q = self._target()
        enable = self.resync == 0
        if not enable:
            self.resync -= 1
            self.last_sent_q = round(self.truth.steer_angle_loop_rad / Q)
        else:
            step = max(-LIMITS.max_step_quanta,
                       min(LIMITS.max_step_quanta, self.target_q - self.last_sent_q))
            self.last_sent_q += step
        msg = self.tx.pack("SteeringCommand", {"SteerEnable": int(enable),
                                               "SteerAngleCmd": self.last_sent_q * Q})
        self.history.append(msg)
        if self.feed(msg, hostile=False) == "rejected":
            self.resync = 2

    def run_to(self, until_s: float, events: list[tuple[float, str]] = (),
               silent: bool = False) -> None:
        """The plant's clock to ``until_s``: the controller's frame every 20 ms (none if
        ``silent``) and the hostile ``events`` (time, attack) at their times."""
        for t, kind in sorted(events):
            while self.next_command_s <= t:
                self._command_at(self.next_command_s, silent)
            self.advance(t)
            self.feed(self._attack_frame(kind))
        while self.next_command_s <= until_s:
            self._command_at(self.next_command_s, silent)
        self.advance(until_s)

    def _command_at(self, t_s: float, silent: bool) -> None:
        self.advance(t_s)
        if not silent:
            self.command()
        self.next_command_s += T

    def calm(self) -> None:
        """The legitimate controller alone for a while."""
        self.run_to(self.clock_s + 0.2)

    def act(self, kind: str, size: int) -> None:
        self.ramp_q = round(self.truth.command_angle_rad / Q)
        r = self.hostile.rng
        n = size * int(r.integers(12, 48))
        span_s = float(r.choice([0.0, 0.001, 0.005, 0.02, 0.06]))
        times = self.clock_s + np.sort(r.random(n)) * span_s
        if kind == "commands":
            self.target_q = self._target()
            self.run_to(self.clock_s + T * int(r.integers(5, 25)))
            return
        if kind == "silence":  # the EPS times out, holds, returns to centre
            self.run_to(self.clock_s + float(r.choice([0.03, 0.1, 0.15, 0.35, 0.6])),
                        silent=True)
            return
        if kind == "late":  # a frame handed late in the plant's tick (its clock ahead)
            if self.ideal:  # keeps the wheel's own clock (see CATCH_UP_RAD)
                return
            self.clock_s += float(r.choice([0.0005, 0.002, 0.01, 0.05, 0.2]))
            self.feed(self._attack_frame("spoof"))
            self.run_to(self.clock_s + T)
            return
        if kind in ("burst", "ramp_burst"):
            times[:] = self.clock_s
        self.run_to(self.clock_s + span_s, [(t, kind) for t in times.tolist()])

    def _attack_frame(self, kind: str) -> can.Message:
        h, r, ts = self.hostile, self.hostile.rng, self.clock_s
        if kind == "burst":
            kind = h.pick(("flip", "edge", "spoof", "replay", "random", "release"))
        base = self.history[-1 - int(r.integers(min(4, len(self.history))))] if \
            self.history else self.tx.pack("SteeringCommand", {"SteerEnable": 1,
                                                               "SteerAngleCmd": 0.0})
        if kind == "random":
            return h.random_frame(ts)
        if kind == "flip":
            return h.flipped(base, ts, "SteeringCommand")
        if kind == "resize":
            return h.resized(base, ts)
        if kind == "not_data":
            return h.not_data(base, ts)
        if kind == "replay":
            old = self.history[int(r.integers(len(self.history)))] if self.history else base
            return _frame(old.arbitration_id, bytes(old.data), ts)
        counter = h.counter((self.last_counter + 1) % COUNTER_MODULUS)
        if kind == "edge":
            name = "SteeringCommand" if r.random() < 0.8 else h.pick(CAR_MESSAGES)
            return h.edge(name, counter, ts)
        # a forged command near the wheel or the last command, at the rate's edges
        wheel_q = round(self.truth.steer_angle_loop_rad / Q)
        last_q = round(self.truth.command_angle_rad / Q)
        elapsed = ts - (self.accepted[1] if self.accepted else 0.0)
        edges = (0, 1, max_step_quanta(elapsed), max_step_quanta(elapsed) + 1,
                 LIMITS.max_step_quanta, 2 * LIMITS.max_step_quanta,
                 2 * LIMITS.max_step_quanta + 2, 1000, 30000)
        if kind == "ramp_burst":  # the ten frames at one time stamp, each 0.3 deg on
            self.ramp_q += LIMITS.max_step_quanta
            angle_q, enable = self.ramp_q, 1
        elif kind == "release" and self.released_q is not None:
            # the released frame far off, then an enabled one where it said
            angle_q, enable, self.released_q = self.released_q, 1, None
        else:
            ref = wheel_q if r.random() < 0.5 else last_q
            angle_q = ref + int(h.pick((-1, 1))) * int(h.pick(edges))
            enable = int(r.random() < 0.8) if kind == "spoof" else 0
        angle_q = max(-32768, min(32767, angle_q))
        if kind == "release" and not enable:
            self.released_q = angle_q
        raw = {"SteerEnable": enable, "SteerAngleCmd": angle_q}
        return _frame(SPECS["SteeringCommand"].frame_id, _pack_raw("SteeringCommand", raw,
                                                                   counter), ts)


@settings(FUZZ, max_examples=PLANT_EXAMPLES)
@given(seed=st.integers(0, 2**32 - 1), variant=st.sampled_from(sorted(EPS_VARIANTS)),
       disengage_at_s=st.one_of(st.none(), st.floats(2.0, 4.0)),
       grab_at_s=st.one_of(st.none(), st.floats(0.6, 3.0)),
       plan=st.lists(st.tuples(st.sampled_from(PLANT_KINDS), st.integers(1, 8)),
                     min_size=25, max_size=50))
# the ideal EPS with no driver event, always: its "following" checks need a stretch of it
@example(seed=1, variant="ideal", disengage_at_s=None, grab_at_s=None,
         plan=[(kind, 4) for kind in PLANT_KINDS] * 2)
def test_hostile_frames_never_make_the_eps_exceed_its_limits(seed, variant, disengage_at_s,
                                                               grab_at_s, plan):
    fuzz = PlantFuzz(seed, variant, disengage_at_s, grab_at_s)
    fuzz.run_to(0.5)
    _run_plan(fuzz, plan, PLANT_BUDGET)
    tally = TALLY.setdefault("plant", Counter())
    tally.update(fuzz.counts)
    tally.update({f"rejected_{k}": v for k, v in fuzz.node.rejections().items()})


def test_the_plant_fuzz_fed_enough_frames_and_reached_every_check():
    """The fuzz test above's tally (run here if it has not run in this process): the frame
    count, and that the attacks reached each of the codec's and the EPS's checks and got
    commands accepted."""
    tally = _tally("plant")
    assert tally["hostile"] >= MIN_PLANT_FRAMES, tally
    for reason in [*RejectReason, *CommandRejection]:
        # this EPS has no key, so that hostile frames reach its own checks; a keyed receiver's
        # hostile frames are tests/test_secoc.py's
        if reason not in SECOC_REJECTIONS:
            assert tally[f"rejected_{reason.name}"] > 0, (reason, tally)
    assert tally["accepted_hostile"] > 0 and tally["accepted_genuine"] > 0, tally
    assert tally["wheel_checks_following"] > 0, tally  # the ideal EPS was fuzzed


def test_at_least_100000_hostile_frames_per_run():
    """The issue's count, over both nodes' fuzz tests."""
    assert _tally("controller")["hostile"] + _tally("plant")["hostile"] >= MIN_FRAMES


# ---- config files ----------------------------------------------------------------------------

#: values of every TOML type, each wrong somewhere: numbers at and past every edge, text, lists,
#: tables, dates
HOSTILE_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2**63), 2**63 - 1),  # TOML's integers are 64-bit
    st.sampled_from([0, -1, 1, 2, 0.0, -0.0, 1e-300, 5e-324, 1e300, -1e300, 2**63 - 1,
                     -(2**63), 0.5, 100, 1e6]),
    st.booleans(),
    st.text(max_size=8),
    st.lists(st.floats(-10.0, 10.0), max_size=6),
    st.lists(st.integers(-3, 3), max_size=6),
    st.dictionaries(st.sampled_from(["a", "x_m", "mass_kg"]), st.integers(), max_size=2),
    st.datetimes().map(lambda d: d.replace(fold=0)),  # TOML has no fold
)
KEY_NAMES = st.text(string.ascii_lowercase + "_", min_size=1, max_size=12)


def _leaves(table: dict, where: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """The dotted keys of every value (not table) in ``table``."""
    out = []
    for key, value in table.items():
        if isinstance(value, dict):
            out += _leaves(value, (*where, key))
        else:
            out.append((*where, key))
    return out


def _tables(table: dict, where: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    return [where] + [t for k, v in table.items() if isinstance(v, dict)
                      for t in _tables(v, (*where, k))]


def _at(doc: dict, where: tuple[str, ...]) -> dict:
    for key in where:
        doc = doc[key]
    return doc


@dataclass(frozen=True)
class Mutation:
    """One change to a valid document, and the key the refusal must name."""

    op: str  # "set" a value, "element" of a list, "unknown" key, "table" to a value
    where: tuple[str, ...]
    value: object = None
    index: int = 0

    def apply(self, doc: dict) -> str:
        """Change ``doc`` in place; the key a refusal must name."""
        if self.op == "unknown":  # a key (at the top: a section) that is not in the format
            key = f"zz_{self.value}"
            _at(doc, self.where)[key] = 1 if self.where else {"a": 1}
            return key
        parent, key = _at(doc, self.where[:-1]), self.where[-1]
        if self.op == "element" and parent[key]:
            parent[key][self.index % len(parent[key])] = self.value
        else:
            parent[key] = self.value
        return key


def mutations(doc: dict, values: st.SearchStrategy = HOSTILE_VALUES
              ) -> st.SearchStrategy[Mutation]:
    leaves, tables = _leaves(doc), _tables(doc)
    lists = [w for w in leaves if isinstance(_at(doc, w[:-1])[w[-1]], list)]
    return st.one_of(
        st.builds(Mutation, st.just("set"), st.sampled_from(leaves), values),
        st.builds(Mutation, st.just("unknown"), st.sampled_from(tables), KEY_NAMES),
        st.builds(Mutation, st.just("table"), st.sampled_from([t for t in tables if t]),
                  values),
        *([st.builds(Mutation, st.just("element"), st.sampled_from(lists), values,
                     st.integers(0, 5))] if lists else []),
    )


def text_edits() -> st.SearchStrategy[list[tuple[int, int, str]]]:
    """Edits of a file's text: (where, how many characters to drop, what to put there)."""
    junk = st.text("[]{}=\"'.,#\n \\-+_:0123456789eEinfatrsu" + string.ascii_letters,
                   max_size=6)
    return st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 3), junk),
                    min_size=1, max_size=4)


def _edit(text: str, edits: list[tuple[int, int, str]]) -> str:
    for where, drop, put in edits:
        i = where % (len(text) + 1)
        text = text[:i] + put + text[i + drop:]
    return text


def _cli(main, argv: list[str]) -> tuple[int, str]:
    """Exit code and stderr of a command line's ``main(argv)``, run in this process."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's own refusals
            code = exc.code
    return code, err.getvalue()


def _one_line(stderr: str, message: str) -> None:
    assert stderr.count("\n") == 1 and message in stderr and "Traceback" not in stderr, stderr


CONTROLLER_DOCS = {p: tomllib.loads(dump_params(profile_defaults(p)))
                   for p in ("tubesteer", "paper")}


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> Path:
    """A directory with a valid path file ``path.csv``."""
    d = tmp_path_factory.mktemp("fuzz")
    x = np.linspace(0.0, 200.0, 401)
    (d / "path.csv").write_text(format_csv(ReferencePath.from_points(x, np.zeros_like(x))))
    return d


def _controller_clis(files: Path, config: Path) -> list[tuple[int, str]]:
    """``config`` through every command line that takes it: ``controller run`` and ``tube``
    and ``hil run`` (each stops at the file before it builds or opens anything)."""
    from controller.__main__ import main as controller
    from hil.__main__ import main as hil

    bus = "virtual:fuzz-never-opened"
    return [
        _cli(controller, ["run", "--path", str(files / "path.csv"), "--config", str(config),
                          "--speeds", "20", "--bus", bus]),
        _cli(controller, ["tube", "--speed", "20", "--config", str(config)]),
        _cli(hil, ["run", "--scenario", "check_step_1m_60kph", "--config", str(config),
                   "--out", str(files / "never-written")]),
    ]


@settings(FUZZ, max_examples=70)
@given(data=st.data(), profile=st.sampled_from(sorted(CONTROLLER_DOCS)))
def test_a_hostile_controller_config_is_refused_naming_the_field_or_taken(files, data,
                                                                         profile):
    doc = tomllib.loads(tomli_w.dumps(CONTROLLER_DOCS[profile]))  # a deep copy
    mutation = data.draw(mutations(CONTROLLER_DOCS[profile]), label="mutation")
    key = mutation.apply(doc)
    text = tomli_w.dumps(doc)
    try:
        parse_params(text, "fuzz.toml")
    except ParamsError as exc:
        message = str(exc)
        assert message.startswith("fuzz.toml: ") and "\n" not in message, message
        assert key in message, (key, message)
    else:
        return
    config = files / "fuzz.toml"
    config.write_text(text)
    for code, stderr in _controller_clis(files, config):
        assert code == 2, stderr
        _one_line(stderr, message.removeprefix("fuzz.toml: "))


@settings(FUZZ, max_examples=200)
@given(edits=text_edits(), profile=st.sampled_from(sorted(CONTROLLER_DOCS)))
def test_a_malformed_controller_config_is_refused_in_one_line_or_taken(edits, profile):
    text = _edit(dump_params(profile_defaults(profile)), edits)
    try:
        parse_params(text, "fuzz.toml")
    except ParamsError as exc:
        assert str(exc).startswith("fuzz.toml: ") and "\n" not in str(exc), str(exc)


PLANT_DOC = tomllib.loads(
    (Path(__file__).resolve().parents[1] / "plant_emulator" / "plant_defaults.toml").read_text())


@settings(FUZZ, max_examples=150)
@given(data=st.data())
def test_a_hostile_plant_config_is_refused_naming_the_key_or_taken(files, data):
    from plant_emulator.__main__ import main as plant

    doc = tomllib.loads(tomli_w.dumps(PLANT_DOC))
    # and integers past TOML's 64 bits, which tomllib reads (an OverflowError until fixed)
    values = HOSTILE_VALUES | st.sampled_from([10**400, -(10**400), 2**64])
    key = data.draw(mutations(PLANT_DOC, values), label="mutation").apply(doc)
    scenario = files / "scenario.toml"
    scenario.write_text(tomli_w.dumps(doc))
    try:
        from_dict = plant_config_from_dict(doc, "fuzz.toml")
    except PlantConfigError as exc:
        message = str(exc)
        assert message.startswith("fuzz.toml: [") and "\n" not in message, message
        assert key in message, (key, message)
    else:
        assert load_plant_config(scenario) == from_dict
        return
    with pytest.raises(PlantConfigError) as from_file:
        load_plant_config(scenario)
    assert str(from_file.value) == message.replace("fuzz.toml", str(scenario), 1)
    code, stderr = _cli(plant, ["run", "--scenario", str(scenario), "--bus",
                                "virtual:fuzz-never-opened", "--duration", "0.1"])
    assert code == 2, stderr
    _one_line(stderr, str(from_file.value))


@settings(FUZZ, max_examples=200)
@given(edits=text_edits())
def test_a_malformed_plant_config_is_refused_in_one_line_or_taken(files, edits):
    scenario = files / "malformed.toml"
    scenario.write_text(_edit(tomli_w.dumps(PLANT_DOC), edits))
    try:
        load_plant_config(scenario)
    except PlantConfigError as exc:
        assert str(exc).startswith(str(scenario)) and "\n" not in str(exc), str(exc)


# ---- path files ------------------------------------------------------------------------------

#: what may stand in a field of a path file: numbers past every edge, and what is not a number
CSV_TOKENS = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "", " ", "1e400", "-1e400", "1e308", "-1e308",
                     "1.7976931348623157e308", "5e-324", "1e-300", "0x10", "1_000", "+5", "-0",
                     "1,2", "\u0661\u0660", "1e", ".", "--1", "\x00", "\u2212" + "1",
                     "x_m", "# 3", "1e6", "-1e6", "80000.01", "1e7"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(-1e4, 1e4).map(repr),
    st.text(max_size=5),
)


def _path_text(with_speed: bool) -> str:
    s = np.linspace(0.0, 60.0, 25)
    return format_csv(ReferencePath.from_points(
        s, 2.0 * np.sin(s / 10.0), np.full_like(s, 12.0) if with_speed else None))


@settings(FUZZ, max_examples=300)
@given(with_speed=st.booleans(), edits=st.lists(st.tuples(
    st.integers(0, 40), st.sampled_from(["field"] * 4 + ["drop", "add", "repeat", "swap",
                                                      "cut", "header", "comment"]),
    st.integers(0, 2), CSV_TOKENS), min_size=1, max_size=3),
    encoding=st.sampled_from(["utf-8", "utf-8-sig", "latin-1", "crlf", "bad-bytes"]))
def test_a_hostile_path_file_is_refused_naming_the_line_or_is_a_finite_path(
        files, with_speed, edits, encoding):
    from controller.__main__ import main as controller

    lines = _path_text(with_speed).splitlines()
    for row, op, col, token in edits:
        i = row % len(lines)
        fields = lines[i].split(",")
        if op == "field":
            fields[col % len(fields)] = token
        elif op == "drop":
            fields.pop(col % len(fields))
        elif op == "add":
            fields.append(token)
        elif op == "repeat":  # a zero-length segment
            lines.insert(i, lines[i])
        elif op == "swap":
            j = (i + 1 + col) % len(lines)
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "cut":
            lines[i] = lines[i][: col * 3]
            del lines[i + 1:]
        elif op == "header":
            lines[0] = token
        else:
            lines.insert(i, "#" + token if col else token.strip() and "#")
        if op in ("field", "drop", "add"):
            lines[i] = ",".join(fields)
    text = "\n".join(lines) + "\n"
    file = files / "fuzz.csv"
    if encoding == "crlf":
        file.write_bytes(text.replace("\n", "\r\n").encode())
    elif encoding == "bad-bytes":
        file.write_bytes(text.encode()[:40] + b"\xff\xfe" + text.encode()[40:])
    else:
        file.write_bytes(text.encode(encoding, errors="replace"))
    try:
        path = load_csv(file)
    except ValueError as exc:
        message = str(exc)
        assert message.startswith(f"{file}:") and "\n" not in message, message
        code, stderr = _cli(controller, ["run", "--path", str(file), "--speeds", "20",
                                         "--bus", "virtual:fuzz-never-opened"])
        assert code == 2, stderr
        _one_line(stderr, message)
        return
    arrays = (path.x_m, path.y_m, path.s_m, path.heading_rad, path.curvature_1pm)
    assert all(np.isfinite(a).all() for a in arrays), path
    assert math.isfinite(path.length_m) and path.length_m >= 10.0 and path.point_count >= 3
    assert path.speed_mps is None or np.isfinite(path.speed_mps).all()


@pytest.mark.parametrize("text", [
    "[vehicle]\nmass_kg = 1" + "0" * 400 + "\n",  # TOML's integers are 64-bit, tomllib's not
    "[vehicle]\nmass_kg = " + "[" * 5000 + "]" * 5000 + "\n",
], ids=["huge-integer", "deep-nesting"])
def test_a_config_that_breaks_the_toml_parser_exits_2_in_one_line(files, text):
    config = files / "gap.toml"
    config.write_text(text)
    for code, stderr in _controller_clis(files, config):
        assert code == 2 and stderr.count("\n") == 1 and "Traceback" not in stderr, stderr
