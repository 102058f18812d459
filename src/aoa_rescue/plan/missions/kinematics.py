"""How long a multirotor takes to fly a leg: a jerk-limited (S-curve) rest-to-rest profile plus settling.

ArduCopter plans waypoint legs as S-curves limited by speed (``WPNAV_SPEED``), acceleration
(``WPNAV_ACCEL``, default 2.5 m/s²; ``WPNAV_ACCEL_Z``, 1 m/s²) and jerk (``WPNAV_JERK``, 1 m/s³), and stops
at each waypoint that has a hold. A 10.7 m leg at 5 m/s then takes 7.0 s of motion (distance / speed says
2.1 s); ArduCopter SITL took about 7.5 s, the rest being the settle before the waypoint counts as reached,
modelled as ``settle_s``. The schedule, the safety checks and the fake vehicle all fly this one model.

Profile: with peak speed v the acceleration phase lasts ``t_a(v) = 2√(v/J)`` when ``v ≤ A²/J`` (a
triangular acceleration pulse), else ``v/A + A/J`` (a trapezoid), and covers ``v·t_a/2``; deceleration
mirrors it. A leg of length D cruises at the speed limit V if ``D ≥ V·t_a(V)``, otherwise the peak speed
is the v with ``v·t_a(v) = D`` (monotonic in v, solved by bisection).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from aoa_rescue.plan.scenario import Landing, TeamConfig

__all__ = [
    "SETTLE_S",
    "Kinematics",
    "Leg",
    "LegProfile",
    "descent_legs",
    "leg_time_s",
    "leg_time_table",
    "rtl_altitude_m",
]

SETTLE_S = 0.5  # after the motion, before a waypoint counts as reached (ArduCopter SITL: 7.5 s vs 7.0 s)


@dataclass(frozen=True)
class Kinematics:
    """A vehicle's limits: horizontal cruise speed (until a DO_CHANGE_SPEED), climb rate, accelerations,
    jerk, and the settle time at the end of each leg."""

    speed_m_s: float
    climb_rate_m_s: float
    accel_m_s2: float = 2.5
    accel_z_m_s2: float = 1.0
    jerk_m_s3: float = 1.0
    settle_s: float = SETTLE_S
    landing: Landing = field(default_factory=Landing)

    @classmethod
    def of(cls, team: TeamConfig) -> Kinematics:
        """A team's flight parameters."""
        return cls(
            team.speed_m_s,
            team.climb_rate_m_s,
            team.accel_m_s2,
            team.accel_z_m_s2,
            team.jerk_m_s3,
            landing=team.landing,
        )


def _accel_time_s(v: float, a: float, j: float) -> float:
    return 2.0 * math.sqrt(v / j) if v <= a * a / j else v / a + a / j


@dataclass(frozen=True)
class LegProfile:
    """A rest-to-rest S-curve over ``distance_m`` as jerk segments ``(duration_s, jerk_m_s3)``."""

    distance_m: float
    segments: tuple[tuple[float, float], ...]

    @classmethod
    def of(cls, distance_m: float, speed_m_s: float, accel_m_s2: float, jerk_m_s3: float) -> LegProfile:
        """The fastest profile within the limits (module docstring)."""
        d, vmax, a, j = float(distance_m), float(speed_m_s), float(accel_m_s2), float(jerk_m_s3)
        if d <= 0.0:
            return cls(0.0, ())
        if vmax * _accel_time_s(vmax, a, j) <= d:
            v = vmax
        else:
            lo, hi = 0.0, vmax
            for _ in range(80):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if mid * _accel_time_s(mid, a, j) < d else (lo, mid)
            v = 0.5 * (lo + hi)
        if v <= a * a / j:
            t1 = math.sqrt(v / j)
            up: list[tuple[float, float]] = [(t1, j), (t1, -j)]
        else:
            up = [(a / j, j), (v / a - a / j, 0.0), (a / j, -j)]
        cruise = max(0.0, (d - v * _accel_time_s(v, a, j)) / v)
        down = [(t, -jj) for t, jj in up]
        return cls(d, (*up, (cruise, 0.0), *down))

    @property
    def duration_s(self) -> float:
        """Time from rest to rest."""
        return sum(t for t, _ in self.segments)

    def distance_at(self, t_s: float) -> float:
        """Distance travelled ``t_s`` after the start (clamped to [0, distance])."""
        s = v = a = 0.0
        left = max(0.0, float(t_s))
        for dt, j in self.segments:
            h = min(dt, left)
            s += v * h + a * h * h / 2 + j * h**3 / 6
            v += a * h + j * h * h / 2
            a += j * h
            left -= h
            if left <= 0.0:
                break
        return min(max(s, 0.0), self.distance_m)


@dataclass(frozen=True)
class Leg:
    """A straight leg from rest to rest: the slower of its horizontal and vertical profiles sets the pace."""

    horizontal_m: float
    vertical_m: float
    pace: LegProfile
    settle_s: float

    @classmethod
    def of(cls, horizontal_m: float, vertical_m: float, kin: Kinematics, speed_m_s: float) -> Leg:
        """The leg's profile at cruise speed ``speed_m_s`` (the current one, after any DO_CHANGE_SPEED)."""
        h = LegProfile.of(horizontal_m, speed_m_s, kin.accel_m_s2, kin.jerk_m_s3)
        v = LegProfile.of(abs(vertical_m), kin.climb_rate_m_s, kin.accel_z_m_s2, kin.jerk_m_s3)
        pace = h if h.duration_s >= v.duration_s else v
        moving = horizontal_m > 1e-9 or abs(vertical_m) > 1e-9
        return cls(horizontal_m, vertical_m, pace, kin.settle_s if moving else 0.0)

    @property
    def duration_s(self) -> float:
        """Motion plus settling."""
        return self.pace.duration_s + self.settle_s

    def fraction_at(self, t_s: float) -> float:
        """Fraction of the leg covered ``t_s`` after its start (1 from the end of the motion on)."""
        if self.pace.distance_m <= 0.0:
            return 1.0
        return self.pace.distance_at(t_s) / self.pace.distance_m


def rtl_altitude_m(alt_m: float, home_m: float, landing: Landing) -> float:
    """The altitude RTL flies home at, from ``alt_m`` and ``home_m`` from home (ArduCopter's
    ``ModeRTL::compute_return_target``): at least ``rtl_alt_m``, never below the current altitude, and
    near home capped by the cone (``rtl_cone_slope`` × distance, if that is above the current altitude)."""
    target = max(alt_m, landing.rtl_alt_m)
    if landing.rtl_cone_slope > 0.0:
        target = min(target, max(alt_m, landing.rtl_cone_slope * home_m))
    return target


def descent_legs(alt_m: float, kin: Kinematics) -> list[tuple[float, Kinematics]]:
    """The landing's vertical legs from ``alt_m`` above home, as ArduCopter's land controller flies them:
    to ``land_alt_low_m`` at ``descent_m_s``, then to the ground at ``land_speed_m_s`` (each an S-curve
    with the vertical acceleration and jerk limits, no settle). Pairs of (target altitude, the leg's
    limits); the caller flies them, then waits ``disarm_after_s``."""
    ld = kin.landing
    legs = []
    if alt_m > ld.land_alt_low_m + 1e-9:
        legs.append((ld.land_alt_low_m, replace(kin, climb_rate_m_s=ld.descent_m_s, settle_s=0.0)))
    if min(alt_m, ld.land_alt_low_m) > 1e-9:
        legs.append((0.0, replace(kin, climb_rate_m_s=ld.land_speed_m_s, settle_s=0.0)))
    return legs


def leg_time_s(
    horizontal_m: float, vertical_m: float, kin: Kinematics, speed_m_s: float | None = None
) -> float:
    """Duration of one leg, settling included."""
    return Leg.of(horizontal_m, vertical_m, kin, kin.speed_m_s if speed_m_s is None else speed_m_s).duration_s


def leg_time_table(
    kin: Kinematics, max_m: float = 800.0
) -> Callable[[NDArray[np.float64]], NDArray[np.float64]]:
    """:func:`leg_time_s` of horizontal legs, vectorised (interpolated every 0.5 m up to ``max_m``, beyond
    it extrapolated at cruise speed): for planners that price thousands of candidate legs."""
    grid = np.arange(0.0, max_m + 0.5, 0.5)
    times = np.array([leg_time_s(float(x), 0.0, kin) if x > 0 else 0.0 for x in grid])

    def legs(d: NDArray[np.float64]) -> NDArray[np.float64]:
        d = np.asarray(d, dtype=np.float64)
        return np.asarray(
            np.where(d <= max_m, np.interp(d, grid, times), times[-1] + (d - max_m) / kin.speed_m_s)
        )

    return legs
