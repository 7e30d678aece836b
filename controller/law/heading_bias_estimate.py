"""The localisation's heading bias, estimated while the car drives: how far the pose's heading
lies from the car's, read from the track the pose's own positions draw.

A heading that is off by a constant b (an IMU mounted a little askew, a dual antenna's
baseline, a map rotated against the localisation) is the one pose error the filter cannot see
by itself: its model explains a car that holds a heading error b and no lateral drift as one
crabbing against a side force, and the controller steers the car to a lateral offset where the
two balance (about 7 cm for 0.01 rad on the paper's car). The positions tell the truth: the car
moves across the path at the angle of its velocity, the heading error plus the sideslip beta,

    de_y/dt = Vx (e_psi + beta),   and with the measured e_psi' = e_psi + b:
    A(t) = integral of Vx (e_psi' + beta) dt - e_y(t) = b D(t) + A(t0),  D(t) = integral Vx dt,

exact for small angles on any path (e_y and e_psi are Frenet coordinates; de_y/dt has no
curvature term). The slope of A against the distance D is b. beta is the steady sideslip of the
filter's model car (:func:`controller.law.model.steady_sideslip_rad`, at the yaw rate and
lateral acceleration the node passes), so the fit takes the crab of a bank or a side wind for
what it is. Readings are taken above ``min_speed_mps``, up to ``max_lateral_acceleration_mps2``
(the linear tyres, where that sideslip holds) and while the car drives along the path: within
``max_heading_error_rad`` and ``max_lateral_error_m`` of it (small angles; a driver going the
other way, or crossing, is not a bias). The trapezoidal integrals run over a stretch of
readings, which ends at a gap of more than ``max_gap_s``, a reading not taken, after
``stretch_s``, or at a jump: a step of A that lies :data:`JUMP_SIGMAS` of the noise from the
slope (a relocalisation, a fix gained or lost). A stretch has its own intercept, so the heading
noise that the integral accumulates stays bounded. The slope is fitted by least squares pooled
over the stretches (each one's centred sums), with exponential forgetting over time (time
constant ``forget_s``, readings taken or not). Its one-sigma uncertainty is the larger of two,
times :data:`SIGMA_INFLATION`: the noise model's (e_y's and e_psi''s noise, each read from its
second differences: e_y's white noise over each stretch's spread of D, and the heading's, which
A integrates into a random walk whose fitted slope scatters about as much as a mean of the
headings does; the residuals would not do, they see the random walk's wander, not its slope),
and the closed stretches' own scatter about the pooled slope, which takes in what the model
misses: a localisation's noise correlated over seconds, a jump below the check's threshold. The
bias in use starts at 0; once the estimate is certain (its sigma at most ``max_sigma_rad``, from
``min_readings`` and ``min_stretches`` at least) and more than :data:`CHANGE_SIGMAS` sigmas from
it, it moves towards the estimate (followed as it changes meanwhile) by at most
``max_step_rad`` a pose, also while readings are not taken, within ``max_bias_rad``. Units: s,
m, rad; times on the node's clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from controller.law.field_checks import check_flags, check_int, check_positive

#: the bias in use moves once the estimate is this many sigmas away from it
CHANGE_SIGMAS = 3.0
#: the slope's sigma times this (the readings' weights and spacing are not the model's even
#: ones)
SIGMA_INFLATION = 1.5
#: a reading whose step of A lies this many sigmas of the noise from the slope's ends the
#: stretch (the pose jumped: a relocalisation, a fix gained or lost)
JUMP_SIGMAS = 6.0
# floors under the noise a jump is judged against [m, rad]: before the noise is known, and
# a localisation whose own steps are smaller than its resolution
_NOISE_FLOOR = (0.01, 0.001)
# the sums of one stretch: weight, D, A, D^2, D A
_W, _D, _A, _DD, _DA = range(5)
# the pool's: weight, Sxx, Sxy, Sxx^2 / m, Sxx b^2 (b the stretch's slope), stretches
_PW, _PDD, _PDA, _PQ, _PBB, _PK = range(6)


@dataclass(frozen=True)
class HeadingBiasEstimateConfig:
    """The online estimate of the pose heading's bias (see the module docstring); ``enabled``
    False takes the heading as it comes."""

    enabled: bool = False
    min_speed_mps: float = 5.0
    max_lateral_acceleration_mps2: float = 1.0
    max_heading_error_rad: float = 0.2
    max_lateral_error_m: float = 2.0
    max_gap_s: float = 0.1
    stretch_s: float = 1.0
    forget_s: float = 120.0
    max_sigma_rad: float = 0.001
    max_step_rad: float = 0.0003
    max_bias_rad: float = 0.05
    min_readings: int = 50
    min_stretches: int = 5

    def __post_init__(self) -> None:
        check_flags(self, ["enabled"])
        check_positive(self, [f.name for f in fields(self)[1:]])
        # a few readings' second differences say nothing of the noise (one may be 0), nor
        # two stretches' slopes of their scatter
        check_int(self, ["min_readings"], 10)
        check_int(self, ["min_stretches"], 3)
        for name in ("max_bias_rad", "max_heading_error_rad"):
            if getattr(self, name) > 0.2:
                # beyond about 11 deg a heading is not biased but wrong (and sin x != x)
                raise ValueError(f"HeadingBiasEstimateConfig.{name} must be at most 0.2 rad, "
                                 f"got {getattr(self, name)!r}")


class HeadingBiasEstimate:
    """The estimate of one node (see the module docstring)."""

    def __init__(self, config: HeadingBiasEstimateConfig) -> None:
        self.config = config
        self.bias_rad = 0.0
        """The bias in use [rad]: taken off each pose's heading."""
        self.estimate_rad = math.nan
        """The latest certain estimate [rad] (NaN before the first)."""
        self.sigma_rad = math.inf
        """Its one-sigma uncertainty [rad] at the latest reading (inf while it cannot be
        told)."""
        self._pool = [0.0] * 6  # forgotten as the rest: its count of stretches too
        # the noise's second differences: sum of e_y's and e_psi''s squared, and their count
        self._noise = [0.0, 0.0, 0.0]
        self._previous: tuple[float, float] | None = None  # (e_y, e_psi') of the pose before
        self._older: tuple[float, float] | None = None  # and of the one before that
        self._stretch: list[float] | None = None
        # the stretch's start time, last reading (t, Vx, e_psi' + beta, e_y) and integrals
        self._start_s = math.nan
        self._last: tuple[float, float, float, float] | None = None
        self._distance_m = 0.0
        self._integral_m = 0.0
        self._forgotten_to_s = math.nan  # the time the sums are forgotten to
        self._moving = False

    def interrupt(self) -> None:
        """End the stretch (a pose not valid, or not taken): the next reading starts one."""
        self._close()

    def reset(self) -> None:
        """End the stretch, the clock stepped back: the next reading starts the forgetting
        anew. The pool stays: the localisation is the same."""
        self._close()
        self._forgotten_to_s = math.nan

    def on_pose(self, t_s: float, lateral_error_m: float, heading_error_rad: float,
                speed_mps: float, sideslip_rad: float, lateral_acceleration_mps2: float
                ) -> float:
        """A valid pose taken at ``t_s``: its lateral and (uncorrected) heading errors against
        the path, the car's speed, the model's sideslip and the measured lateral acceleration
        then; returns :attr:`bias_rad`."""
        cfg = self.config
        values = (t_s, lateral_error_m, heading_error_rad, speed_mps, sideslip_rad,
                  lateral_acceleration_mps2)
        if not all(math.isfinite(v) for v in values):
            self._close()
            return self._step()
        last = self._last
        if last is not None and t_s <= last[0]:
            self.reset()  # back in time: what came before is on another time line
            return self._step()
        self._forget(t_s)
        if speed_mps < cfg.min_speed_mps or \
                abs(lateral_acceleration_mps2) > cfg.max_lateral_acceleration_mps2 or \
                abs(heading_error_rad) > cfg.max_heading_error_rad or \
                abs(lateral_error_m) > cfg.max_lateral_error_m:
            # beyond the linear tyres, or not driving along the path (small angles)
            self._close()
            return self._step()
        angle = heading_error_rad + sideslip_rad
        if last is not None and (t_s - last[0] > cfg.max_gap_s
                                 or t_s - self._start_s > cfg.stretch_s):
            self._close()
            last = None
        if last is not None:
            dt = t_s - last[0]
            step_d = 0.5 * (last[1] + speed_mps) * dt
            step_a = 0.5 * (last[1] * last[2] + speed_mps * angle) * dt \
                - (lateral_error_m - last[3])
            if self._jumped(step_d, step_a):
                self._close()
                last = None
            else:
                self._distance_m += step_d
                self._integral_m += step_a + (lateral_error_m - last[3])
        if last is None:
            self._start_s = t_s
            self._stretch = [0.0] * 5
            self._distance_m = self._integral_m = 0.0
        self._last = (t_s, speed_mps, angle, lateral_error_m)
        self._take_noise(lateral_error_m, heading_error_rad)
        self._add(self._distance_m, self._integral_m - lateral_error_m)
        self._fit()
        return self._step()

    def _jumped(self, step_d: float, step_a: float) -> bool:
        """Whether A's step over one reading lies beyond :data:`JUMP_SIGMAS` of the noise from
        what the bias in use and the last estimate make of the distance ``step_d``."""
        n = self._noise[2]
        var_y = self._noise[0] / (6.0 * n) if n >= 1.0 else 0.0
        var_h = self._noise[1] / (6.0 * n) if n >= 1.0 else 0.0
        var_y, var_h = max(var_y, _NOISE_FLOOR[0] ** 2), max(var_h, _NOISE_FLOOR[1] ** 2)
        slope = self.estimate_rad if math.isfinite(self.estimate_rad) else self.bias_rad
        # e_y's noise enters a step twice (the two readings), the heading's once
        sigma = math.sqrt(2.0 * var_y + step_d * step_d * var_h)
        return abs(step_a - slope * step_d) > JUMP_SIGMAS * sigma

    def _take_noise(self, e_y: float, e_psi: float) -> None:
        """The noise of e_y and e_psi' from their second differences along the stretch: the
        car's own motion adds about a dt^2 to one (1e-3 m at 2 m/s^2), the noise sqrt(6)
        times its standard deviation."""
        before, self._previous = self._previous, (e_y, e_psi)
        if before is None or self._older is None:
            self._older = before
            return
        (y1, h1), (y0, h0) = before, self._older
        self._older = before
        dy, dh = e_y - 2.0 * y1 + y0, e_psi - 2.0 * h1 + h0
        self._noise[0] += dy * dy
        self._noise[1] += dh * dh
        self._noise[2] += 1.0

    def _forget(self, t_s: float) -> None:
        """Forget the sums over the time since they were last forgotten (readings taken or
        not)."""
        since = t_s - self._forgotten_to_s
        self._forgotten_to_s = t_s
        if not since > 0.0:  # the first reading, or NaN
            return
        keep = math.exp(-since / self.config.forget_s)
        self._noise = [keep * v for v in self._noise]
        self._pool = [keep * v for v in self._pool]
        if self._stretch is not None:
            self._stretch = [keep * v for v in self._stretch]

    def _add(self, d: float, a: float) -> None:
        s = self._stretch
        assert s is not None
        s[_W] += 1.0
        s[_D] += d
        s[_A] += a
        s[_DD] += d * d
        s[_DA] += d * a

    @staticmethod
    def _centred(s: list[float]) -> tuple[float, float, float]:
        """(weight, Sxx, Sxy) of a stretch's sums, centred on its own means."""
        w = s[_W]
        return w, s[_DD] - s[_D] * s[_D] / w, s[_DA] - s[_D] * s[_A] / w

    def _close(self) -> None:
        """Fold the stretch's centred sums and its slope into the pool and start none."""
        s = self._stretch
        if s is not None and s[_W] >= 3.0:
            w, sxx, sxy = self._centred(s)
            if sxx > 0.0:
                pool = self._pool
                pool[_PW] += w
                pool[_PDD] += sxx
                pool[_PDA] += sxy
                pool[_PQ] += sxx * sxx / w
                pool[_PBB] += sxy * sxy / sxx  # Sxx b^2
                pool[_PK] += 1.0
        self._stretch = None
        self._last = None
        self._previous = self._older = None

    def _fit(self) -> None:
        """The estimate from the pool and the stretch, when certain, and whether the bias in
        use is to move towards it."""
        cfg = self.config
        pool = self._pool
        w, dd, da, q = pool[_PW], pool[_PDD], pool[_PDA], pool[_PQ]
        s = self._stretch
        if s is not None and s[_W] >= 3.0:
            ws, sxx, sxy = self._centred(s)
            w, dd, da, q = w + ws, dd + sxx, da + sxy, q + sxx * sxx / ws
        n = self._noise[2]
        self.sigma_rad = math.inf
        if not (dd > 0.0 and w >= cfg.min_readings and n >= 0.5 * cfg.min_readings
                and pool[_PK] > cfg.min_stretches - 0.5 and pool[_PDD] > 0.0):
            return
        slope = da / dd
        # the noise model: each stretch's slope scatters by e_y's white noise over its spread
        # of D and by the heading's, which A integrates into a random walk (its fitted slope
        # over m readings scatters by 6 sigma^2 / (5 m), as a mean of the headings would by
        # sigma^2 / m); the pool weighs the stretches by their Sxx
        var_y, var_h = self._noise[0] / (6.0 * n), self._noise[1] / (6.0 * n)
        modelled = var_y / dd + 1.2 * var_h * q / (dd * dd)
        # and the closed stretches' own scatter about the pooled slope: what the noise model
        # misses (noise correlated over seconds, a jump below the jump check's threshold)
        closed = pool[_PDA] / pool[_PDD]
        scatter = max(pool[_PBB] - closed * pool[_PDA], 0.0) / (
            (pool[_PK] - 1.0) * pool[_PDD])
        self.sigma_rad = SIGMA_INFLATION * math.sqrt(max(modelled, scatter))
        if not self.sigma_rad <= cfg.max_sigma_rad:
            return
        self.estimate_rad = slope
        if abs(slope - self.bias_rad) > CHANGE_SIGMAS * self.sigma_rad:
            self._moving = True
        # else within its uncertainty of the bias in use: noise, not news (a move under way
        # goes on to the estimate)

    def _step(self) -> float:
        """One pose's move of the bias in use towards the estimate (also while the readings
        are not taken: the estimate stands); returns it."""
        if self._moving:
            cfg = self.config
            target = min(max(self.estimate_rad, -cfg.max_bias_rad), cfg.max_bias_rad)
            gap = target - self.bias_rad
            self._moving = abs(gap) > cfg.max_step_rad
            self.bias_rad += min(max(gap, -cfg.max_step_rad), cfg.max_step_rad)
        return self.bias_rad
