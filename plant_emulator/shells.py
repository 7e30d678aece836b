"""The two shells that run a :class:`plant_emulator.node.PlantNode` on a bus.

:func:`run_lockstep` (simulated time, deterministic) and :func:`run_realtime` (paced by the wall
clock). Both stop on SIGINT/SIGTERM (when run in the main thread), on a ``stop`` event, or after
``duration_s`` of simulated time, and write the ground truth to a
:class:`plant_emulator.truth_sink.TruthSink` if given one.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import can

from dbc.node_signals import stop_on_signals
from plant_emulator.node import PlantNode
from plant_emulator.truth_sink import TruthSink


@dataclass
class RunSummary:
    """What a shell did: simulated time reached [s], frame counts, and why it stopped.

    ``commands_missed`` (lockstep): cycles whose command did not arrive within the wait.
    ``late_ticks``, ``max_lateness_s`` (real time): ticks whose frames left more than one tick
    after their deadline, and the worst delay [s] from a deadline to its frames leaving.
    """

    sim_time_s: float = 0.0
    frames_sent: int = 0
    send_errors: int = 0
    frames_received: int = 0
    commands_missed: int = 0
    late_ticks: int = 0
    max_lateness_s: float = 0.0
    stop_reason: str = ""
    rejections: dict[str, int] = field(default_factory=dict)


def _send(bus: can.BusABC, frames: list[can.Message], summary: RunSummary) -> None:
    for msg in frames:
        try:
            bus.send(msg)
            summary.frames_sent += 1
        except can.CanError:
            summary.send_errors += 1


def _publish_truth(node: PlantNode, truth: TruthSink | None) -> None:
    samples = node.pop_truth_samples()
    if truth is not None:
        for sample in samples:
            truth.write(sample)


def run_lockstep(bus: can.BusABC, node: PlantNode, *, duration_s: float,
                 command_wait_s: float = 0.5, truth: TruthSink | None = None,
                 stop: threading.Event | None = None) -> RunSummary:
    """Run in simulated time, one SteeringCommand cycle (20 ms) at a time.

    Each cycle: send the frames due by the cycle's start, then wait (wall clock, at most
    ``command_wait_s``) until a SteeringCommand frame arrives, handing every received frame to
    the node at the cycle's simulated time; then simulate the next cycle. With a deterministic
    controller that answers within the wait, the same seed gives bit-identical frames.
    """
    stop = stop or threading.Event()
    summary = RunSummary()
    with stop_on_signals(stop):
        frames = node.advance(node.time_s)
        while True:
            _send(bus, frames, summary)
            _publish_truth(node, truth)
            if stop.is_set():
                summary.stop_reason = "stopped"
                break
            if node.time_s >= duration_s - 1e-9:
                summary.stop_reason = "duration"
                break
            if not _await_command(bus, node, command_wait_s, stop, summary):
                summary.commands_missed += 1
            frames = node.advance(node.time_s + node.command_cycle_s)
    summary.sim_time_s = node.time_s
    summary.rejections = node.rejections()
    return summary


def _await_command(bus: can.BusABC, node: PlantNode, wait_s: float, stop: threading.Event,
                   summary: RunSummary) -> bool:
    deadline = time.monotonic() + wait_s
    now_s = node.time_s
    while not stop.is_set():
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            return False
        # Short slices so that a stop request is seen promptly.
        msg = bus.recv(timeout=min(remaining, 0.05))
        if msg is None:
            continue
        summary.frames_received += 1
        node.on_frame(msg, now_s)
        if node.is_command(msg):
            return True
    return False


def run_realtime(bus: can.BusABC, node: PlantNode, *, duration_s: float, tick_s: float = 0.001,
                 truth: TruthSink | None = None,
                 stop: threading.Event | None = None) -> RunSummary:
    """Run paced by the wall clock: every ``tick_s`` [s] (absolute deadlines on
    ``time.monotonic``) simulate up to the tick, send the frames due, and hand every frame
    received before the next deadline to the node at its wall-clock arrival time.

    A tick whose frames leave more than one tick after its deadline counts in ``late_ticks``;
    the simulation catches up on the next tick (frames keep their simulated time stamps).
    """
    stop = stop or threading.Event()
    summary = RunSummary()
    start_s = node.time_s
    t0 = time.monotonic()
    k = 0
    with stop_on_signals(stop):
        while True:
            frames = node.advance(start_s + k * tick_s)
            _send(bus, frames, summary)
            _publish_truth(node, truth)
            if stop.is_set():
                summary.stop_reason = "stopped"
                break
            lateness_s = time.monotonic() - (t0 + k * tick_s)
            summary.max_lateness_s = max(summary.max_lateness_s, lateness_s)
            if lateness_s > tick_s:
                summary.late_ticks += 1  # this tick's frames left after the next deadline
            if node.time_s >= duration_s - 1e-9:
                summary.stop_reason = "duration"
                break
            k += 1
            deadline = t0 + k * tick_s
            while not stop.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0.0:
                    break
                msg = bus.recv(timeout=remaining)
                if msg is None:
                    continue
                summary.frames_received += 1
                node.on_frame(msg, start_s + time.monotonic() - t0)
    summary.sim_time_s = node.time_s
    summary.rejections = node.rejections()
    return summary
