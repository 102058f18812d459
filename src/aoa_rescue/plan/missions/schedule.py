"""When each vehicle is where: piecewise-linear tracks flown from the mission items themselves.

The kinematic model is the one the fake vehicle flies (``missions.kinematics``): every leg is a straight
line flown as a jerk-limited S-curve from rest to rest, the slower of its horizontal and vertical
profiles setting the pace, then a settle; take-off goes straight up; a hold of param1 seconds (as the
vehicle stores it) at each waypoint; ``DO_CHANGE_SPEED`` sets the horizontal speed. Take-off waits
``takeoff_delay_s`` on the ground (spool-up) and climbs; RTL climbs to ``rtl_alt_m`` if below it (capped
near home by ``rtl_cone_slope``), flies home at that altitude, hovers
``rtl_loiter_s`` and lands; land descends where it is: fast to ``land_alt_low_m``, then at
``land_speed_m_s``, then ``disarm_after_s`` on the ground (``scenario.Landing``: ArduCopter's
parameters). All vehicles start at t = 0.

Each leg is sampled at ``SAMPLES_PER_LEG`` instants of its profile and the track is linear between
those breakpoints; the closest approach of two such tracks is exact for the sampled tracks (on every
interval between the union of both breakpoints the relative position is linear in time), and the
sampled track is within a few centimetres of the S-curve on our legs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.plan.missions.items import MavCmd, Mission
from aoa_rescue.plan.missions.kinematics import Kinematics, Leg, descent_legs, rtl_altitude_m

__all__ = ["SAMPLES_PER_LEG", "Approach", "Kinematics", "Track", "closest_approach", "fly"]

Array = NDArray[np.float64]
SAMPLES_PER_LEG = 12


@dataclass(frozen=True)
class Track:
    """One vehicle's flight in a common local frame.

    Attributes:
        label: the mission's ``team/vehicle (sysid N)``.
        t_s: breakpoint times, non-decreasing, from 0 (start) to landing.
        enu_m: ``(N, 3)`` East, North, Up at each breakpoint; linear in between.
        item: the index into ``mission.items`` being flown on the interval that starts at each breakpoint.
        reached_s: for each item index with a position, ``(arrival, departure)`` times.
    """

    label: str
    t_s: Array
    enu_m: Array
    item: NDArray[np.int64]
    reached_s: dict[int, tuple[float, float]]

    @property
    def duration_s(self) -> float:
        """Take-off to touch-down."""
        return float(self.t_s[-1])

    @property
    def path_m(self) -> float:
        """Total 3-D distance flown."""
        return float(np.sum(np.linalg.norm(np.diff(self.enu_m, axis=0), axis=1)))

    def at(self, t_s: Array) -> Array:
        """Positions ``(len(t), 3)`` at the given times (before 0: at home; after landing: landed)."""
        t = np.asarray(t_s, dtype=np.float64)
        return np.stack([np.interp(t, self.t_s, self.enu_m[:, j]) for j in range(3)], axis=-1)

    def item_at(self, t_s: float) -> int:
        """The item index being flown at time t."""
        i = int(np.searchsorted(self.t_s, t_s, side="right")) - 1
        return int(self.item[min(max(i, 0), len(self.item) - 1)])


def fly(mission: Mission, kin: Kinematics, ref_lat_deg: float, ref_lon_deg: float) -> Track:
    """The track of ``mission`` in the ENU frame at the reference point (see the module docstring)."""
    lat = [mission.home_lat_e7 / 1e7] + [it.lat_deg for it in mission.items]
    lon = [mission.home_lon_e7 / 1e7] + [it.lon_deg for it in mission.items]
    e, n, _ = geodetic_to_enu(lat, lon, np.zeros(len(lat)), ref_lat_deg, ref_lon_deg)
    home = np.array([e[0], n[0], 0.0])
    pos = home.copy()
    speed = kin.speed_m_s
    times, points = [0.0], [pos.copy()]
    items: list[int] = []
    reached: dict[int, tuple[float, float]] = {}

    def land(index: int) -> None:
        for alt, limits in descent_legs(float(pos[2]), kin):
            go(np.array([pos[0], pos[1], alt]), index, limits)
        _hold(times, points, items, pos, kin.landing.disarm_after_s, index)

    def go(target: Array, index: int, limits: Kinematics = kin) -> None:
        nonlocal pos
        start = pos.copy()
        leg = Leg.of(math.hypot(target[0] - pos[0], target[1] - pos[1]), target[2] - pos[2], limits, speed)
        if leg.duration_s <= 0.0:
            return
        t0, motion = times[-1], leg.pace.duration_s
        for t in np.linspace(motion / SAMPLES_PER_LEG, motion, SAMPLES_PER_LEG) if motion > 0 else []:
            items.append(index)
            times.append(t0 + float(t))
            points.append(start + leg.fraction_at(float(t)) * (np.asarray(target) - start))
        pos = np.array(target, dtype=np.float64)
        points[-1] = pos.copy()
        if leg.settle_s > 0:
            _hold(times, points, items, pos, leg.settle_s, index)

    for i, it in enumerate(mission.items):
        cmd = it.command
        if cmd == MavCmd.NAV_TAKEOFF:
            if pos[2] <= 1e-9 and kin.landing.takeoff_delay_s > 0:
                _hold(times, points, items, pos, kin.landing.takeoff_delay_s, i)
            go(np.array([pos[0], pos[1], it.alt_m]), i)
            reached[i] = (times[-1], times[-1])
        elif cmd == MavCmd.NAV_WAYPOINT:
            go(np.array([e[i + 1], n[i + 1], it.alt_m]), i)
            arrive = times[-1]
            if it.param1 > 0:
                _hold(times, points, items, pos, it.param1, i)
            reached[i] = (arrive, times[-1])
        elif cmd == MavCmd.DO_CHANGE_SPEED:
            if it.param2 > 0:
                speed = it.param2
        elif cmd == MavCmd.NAV_RETURN_TO_LAUNCH:
            up = rtl_altitude_m(float(pos[2]), math.hypot(home[0] - pos[0], home[1] - pos[1]), kin.landing)
            go(np.array([pos[0], pos[1], up]), i)
            go(np.array([home[0], home[1], up]), i)
            if kin.landing.rtl_loiter_s > 0:
                _hold(times, points, items, pos, kin.landing.rtl_loiter_s, i)
            land(i)
            reached[i] = (times[-1], times[-1])
        elif cmd == MavCmd.NAV_LAND:
            land(i)
            reached[i] = (times[-1], times[-1])
    items.append(items[-1] if items else 0)
    return Track(mission.label, np.array(times), np.array(points), np.array(items, dtype=np.int64), reached)


def _hold(
    times: list[float], points: list[Array], items: list[int], pos: Array, hold_s: float, index: int
) -> None:
    items.append(index)
    times.append(times[-1] + hold_s)
    points.append(pos.copy())


@dataclass(frozen=True)
class Approach:
    """The closest approach of two tracks: distance, when, and the items each was flying."""

    distance_m: float
    t_s: float
    item_a: int
    item_b: int


def closest_approach(a: Track, b: Track) -> Approach:
    """Exact minimum 3-D distance between two piecewise-linear tracks over the whole flight of both."""
    t = np.union1d(a.t_s, b.t_s)
    r = b.at(t) - a.at(t)
    r0, dr = r[:-1], np.diff(r, axis=0)
    dd = np.einsum("ij,ij->i", dr, dr)
    s = np.where(dd > 0, np.clip(-np.einsum("ij,ij->i", r0, dr) / np.where(dd > 0, dd, 1.0), 0.0, 1.0), 0.0)
    dist = np.linalg.norm(r0 + s[:, None] * dr, axis=1)
    dist = np.append(dist, np.linalg.norm(r[-1]))
    s = np.append(s, 0.0)
    j = int(np.argmin(dist))
    tj = float(t[j] + s[j] * (t[j + 1] - t[j])) if j < len(t) - 1 else float(t[-1])
    return Approach(float(dist[j]), tj, a.item_at(tj), b.item_at(tj))
