"""Freshness and validity of the controller's inputs, one monitor per DBC message.

A signal is fresh while its newest accepted frame is younger than ``stale_after_cycles`` times
the message's ``GenMsgCycleTime`` (3 cycles by default: 30 ms for the 10 ms frames, 60 ms for the
pose, 150 ms for the driver request). A rejected frame (bad CRC, repeated or jumped counter,
wrong length, value out of range) does not refresh anything: a frozen counter or a stream of
corrupted frames makes the input stale as surely as silence does. Rejections are counted by
reason, and so are frames the controller does not listen to.

An input stamped later than ``now_s`` is not fresh either: that is a clock that stepped back, and
``now - last`` would be negative, below any timeout, for as long as the step.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from controller.node.modes import FaultReason
from dbc.codec import Decoded, Rejected, VehicleDatabase

#: The messages the controller needs, and the fault each one's loss means.
REQUIRED = {
    "PosePosition": FaultReason.POSE_STALE,
    "PoseHeading": FaultReason.POSE_STALE,
    "VehicleDynamics": FaultReason.DYNAMICS_STALE,
    "SteeringStatus": FaultReason.STEERING_STALE,
    "DriverRequest": FaultReason.DRIVER_REQUEST_STALE,
}


@dataclass
class InputMonitor:
    """Last accepted time of each required message, and counters of what was refused."""

    db: VehicleDatabase
    stale_after_cycles: float = 3.0
    last_accepted_s: dict[str, float] = field(default_factory=dict)
    rejected: Counter = field(default_factory=Counter)
    last_rejected_s: dict[str, float] = field(default_factory=dict)
    lost_frames: int = 0

    def accepted(self, decoded: Decoded, now_s: float) -> None:
        self.last_accepted_s[decoded.name] = now_s
        self.lost_frames += decoded.lost_frames

    def refused(self, rejected: Rejected, now_s: float) -> None:
        self.rejected[rejected.reason.value] += 1
        if rejected.name is not None:
            self.last_rejected_s[rejected.name] = now_s

    def __post_init__(self) -> None:
        # worked out once: stale() runs on every cycle
        self._timeouts = {name: self.timeout_s(name) for name in REQUIRED}

    def forget(self) -> None:
        """Drop every time taken (the clock they were taken on stepped back): each input is
        stale until its next accepted frame. The counters are kept."""
        self.last_accepted_s.clear()
        self.last_rejected_s.clear()

    def timeout_s(self, name: str) -> float:
        cycle = self.db.spec(name).cycle_time_s or 0.1
        return self.stale_after_cycles * cycle

    def fresh(self, name: str, now_s: float) -> bool:
        """Whether the message ``name``'s newest accepted frame is fresh at ``now_s``."""
        last = self.last_accepted_s.get(name)
        return last is not None and 0.0 <= now_s - last <= self.timeout_s(name)

    def stale(self, now_s: float) -> FaultReason:
        """The first required input that is not fresh at ``now_s`` (NONE if all are).

        A stale input whose own frames were recently rejected is reported as an E2E error. An
        input accepted after ``now_s`` (the clock stepped back) is not fresh.
        """
        timeouts = self._timeouts
        for name, reason in REQUIRED.items():
            last = self.last_accepted_s.get(name)
            if last is None or not 0.0 <= now_s - last <= timeouts[name]:
                refused = self.last_rejected_s.get(name)
                recent_reject = refused is not None and 0.0 <= now_s - refused <= timeouts[name]
                return FaultReason.E2E_ERROR if recent_reject and last is not None else reason
        return FaultReason.NONE
