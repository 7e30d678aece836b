"""The Fiala brush tyre, lateral force of one axle.

Fiala's brush model with a single friction coefficient (no distinction between peak and sliding
friction), as written by Pacejka, *Tire and Vehicle Dynamics*, ch. 3, and used for automated
driving at the limits by Hindiyeh & Gerdes (2014). It takes the cornering stiffness ``C`` and the
force limit ``mu Fz`` directly, so at small slip it reduces to ``Fy = C alpha``: the linear tyre
the controller assumes, with the same ``C``.

Sign convention: ``slip_rad`` is the angle from the tyre's velocity vector to the wheel plane,
positive counter-clockwise, so a positive slip gives a positive (leftward) force. This is the
convention of the controller's linear model (``Fy = C (delta - theta_v)``).
"""

from __future__ import annotations

import math


def saturation_slip_rad(cornering_stiffness_npr: float, force_limit_n: float) -> float:
    """The slip angle [rad] at which the brush model's contact patch slides completely.

    ``atan(3 mu Fz / C)``; beyond it the force stays at ``mu Fz``.
    """
    return math.atan(3.0 * force_limit_n / cornering_stiffness_npr)


def fiala_lateral_force_n(slip_rad: float, cornering_stiffness_npr: float,
                          force_limit_n: float) -> float:
    """Lateral force [N] of an axle at slip angle ``slip_rad`` [rad].

    ``cornering_stiffness_npr`` [N/rad] is the axle's (both tyres), ``force_limit_n`` [N] is
    ``mu Fz`` of the axle (already reduced for any longitudinal force the axle carries).
    A zero ``force_limit_n`` (an unloaded or fully driven axle) gives zero force.
    """
    tan_a = math.tan(slip_rad)
    linear = cornering_stiffness_npr * tan_a
    if tan_a == 0.0 or abs(linear) >= 3.0 * force_limit_n:
        return math.copysign(force_limit_n, tan_a) if tan_a != 0.0 else 0.0
    # The brush model's cubic, written in u = C tan(a) / (3 mu Fz), |u| < 1, so that it stays
    # finite for any small limit; it meets mu Fz with zero slope at u = 1.
    u = linear / (3.0 * force_limit_n)
    return linear * (1.0 - abs(u) + u * u / 3.0)
