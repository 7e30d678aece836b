"""The steering law of a configuration's profile: the tubesteer MPC's
(:class:`controller.law.lookahead_steering.LookaheadSteering`) or the paper's
(:class:`controller.law.paper_steering.PaperSteering`). The node runs it; ``controller prepare``
builds its offline design."""

from __future__ import annotations

from controller.law.lookahead_steering import LookaheadSteering
from controller.law.mpc import TubeMpc
from controller.law.paper_steering import PaperSteering
from controller.law.steering_law import SteeringLaw
from controller.node.params import ControllerParams


def steering_law(setup: ControllerParams, mpc: TubeMpc | None = None) -> SteeringLaw:
    """The steering law of ``setup``'s profile (``mpc``: the paper profile's, if built)."""
    if setup.profile == "tubesteer":
        return LookaheadSteering(setup.vehicle, setup.actuator, setup.lookahead)
    return PaperSteering(setup.vehicle, mpc or TubeMpc(setup.vehicle, setup.disturbance,
                                                       setup.mpc),
                         setup.preview, setup.blend, offset_free=setup.node.offset_free,
                         preview_in_qp=setup.node.preview_in_qp)
