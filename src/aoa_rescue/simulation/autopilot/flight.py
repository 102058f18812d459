"""Kinematic flight of the fake vehicle: modes, mission execution, take-off, hover, RTL and land.

The model is the one the planner's schedule assumes (``missions.schedule``): straight legs flown as
jerk-limited S-curves from rest to rest with a settle at the end (``missions.kinematics``); holds of
param1 seconds, begun after the settle; take-off waits its spool-up on the ground; RTL flies home at the
current altitude, hovers, descends fast, then slowly, and disarms a moment after touch-down; land does
the same where it is (``scenario.Landing``, ``kinematics.descent_legs``).
MISSION_ITEM_REACHED is sent when an item *completes*, as ArduCopter does: a hover waypoint after its
hold, ``DO_CHANGE_SPEED`` at once, take-off at its altitude. With ``rtl_in_auto`` (ArduPilot) a mission's
RTL is flown inside AUTO and reported reached after landing and disarming, and the vehicle stays in
AUTO; otherwise (PX4) it switches to RTL mode. :meth:`Flight.step` advances by simulated seconds and
carries what is left of a step into the next leg or item, so a coarse step (a large speed-up) loses no
time.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.link.commands import MissionState
from aoa_rescue.plan.missions.items import MavCmd, MissionItem
from aoa_rescue.plan.missions.kinematics import Kinematics, Leg, descent_legs, rtl_altitude_m
from aoa_rescue.plan.scenario import Landing

__all__ = ["Flight", "FlightMode", "MissionState"]

Array = NDArray[np.float64]
_EPS_M = 1e-6


class FlightMode(enum.Enum):
    """What the autopilot is doing (each dialect maps its own custom modes onto these)."""

    STABILIZE = "stabilize"
    GUIDED = "guided"
    AUTO = "auto"
    LOITER = "loiter"
    RTL = "rtl"
    LAND = "land"


@dataclass
class Flight:
    """The vehicle's kinematic state around its home (ENU metres, up relative to take-off).

    ``items`` are in the vehicle's wire numbering; ``first_seq`` is the first one to fly (1 on ArduPilot,
    whose seq 0 is home; 0 on PX4). ``on_reached(seq)`` is called when an item is reached.
    """

    home_lat_deg: float
    home_lon_deg: float
    speed_m_s: float = 5.0
    climb_rate_m_s: float = 2.5
    items: list[MissionItem] = field(default_factory=list)
    first_seq: int = 1
    on_reached: Callable[[int], None] | None = None
    accel_m_s2: float = 2.5
    accel_z_m_s2: float = 1.0
    jerk_m_s3: float = 1.0
    rtl_in_auto: bool = True
    landing: Landing = field(default_factory=Landing)
    pos_m: Array = field(default_factory=lambda: np.zeros(3))
    armed: bool = False
    mode: FlightMode = FlightMode.STABILIZE
    current_seq: int = 0
    state: MissionState = MissionState.NO_MISSION
    flight_time_s: float = 0.0
    _hold_left_s: float | None = None
    _guided_target: Array | None = None
    _targets: dict[int, Array] = field(default_factory=dict)
    _leg: tuple[Array, Array, Leg, float] | None = None  # start, target, profile, time flown on it
    _legs_done: int = 0
    # the landing in progress: (wait s, target or None, the leg's limits or None), and what it is for
    _phases: list[tuple[float, Array | None, Kinematics | None]] | None = None
    _phases_for: tuple[FlightMode, int] | None = None

    def load(self, items: list[MissionItem], current: int | None = None) -> bool:
        """A new mission. On the ground, or with no mission running, it starts from its first item.
        Uploaded while a mission runs in AUTO, it replaces the old one as the autopilots do:

        - ArduPilot keeps the current item's index and restarts it, changed or not (its change
          detector looks beyond the current item; recorded: an identical upload in AUTO still said
          "Auto mission changed, restarted command" once per item): a hold begins again, a leg to a
          changed position starts anew from where the vehicle is, a leg to the same one flies on (the
          recorded restart cost it 0.5 s);
        - PX4 continues from the item uploaded with ``current`` = 1, else from the same index, and
          re-flies it (``MissionBase::updateMavlinkMission`` → ``onMissionUpdate``: triplets reset).

        Returns True when a running item was restarted (ArduPilot then says so in a STATUSTEXT)."""
        running = self.mode is FlightMode.AUTO and self.state is MissionState.ACTIVE and not self.landed
        old = list(self.items)
        self.items = list(items)
        self._targets = {}
        self._set_targets()
        if running and self.items:
            last = len(self.items) - 1
            if self.first_seq == 1:  # ArduPilot
                seq = min(self.current_seq, last)
                changed = seq >= len(old) or old[seq] != self.items[seq] or seq != self.current_seq
            else:
                seq = min(current if current is not None else self.current_seq, last)
                changed = True
            self.current_seq = max(seq, self.first_seq)
            self._hold_left_s = None  # a hold in progress begins again
            if changed:
                self._leg = None
            return self.first_seq == 1 or changed
        self.current_seq = self.first_seq if len(items) > self.first_seq else 0
        self.state = MissionState.NOT_STARTED if items else MissionState.NO_MISSION
        self._hold_left_s = None
        self._leg = None
        return False

    def _set_targets(self) -> None:
        for seq, it in enumerate(self.items):
            if it.has_position and seq >= self.first_seq:
                e, n, _ = geodetic_to_enu(it.lat_deg, it.lon_deg, 0.0, self.home_lat_deg, self.home_lon_deg)
                self._targets[seq] = np.array([float(e), float(n), it.alt_m])

    @property
    def landed(self) -> bool:
        """On the ground."""
        return bool(self.pos_m[2] <= _EPS_M)

    def start_mission(self, first_seq: int | None = None) -> None:
        """Fly the mission in AUTO from ``first_seq`` (default: the first item)."""
        if first_seq is not None and first_seq >= self.first_seq:
            self.current_seq = first_seq
        elif self.state in (MissionState.COMPLETE, MissionState.NOT_STARTED):
            self.current_seq = self.first_seq
        self.mode = FlightMode.AUTO
        self.state = MissionState.ACTIVE
        self._hold_left_s = None
        self._leg = None

    def set_current(self, seq: int) -> None:
        """MISSION_SET_CURRENT: in AUTO the vehicle starts flying item ``seq`` at once (ArduPilot's
        ``set_current_cmd``); otherwise it starts from there."""
        if not self.first_seq <= seq < len(self.items):
            return
        self.current_seq = seq
        self._hold_left_s = None
        self._leg = None
        if self.state is MissionState.COMPLETE:
            self.state = MissionState.NOT_STARTED

    def takeoff(self, alt_m: float) -> None:
        """GUIDED take-off to ``alt_m`` above home."""
        self.mode = FlightMode.GUIDED
        self._guided_target = np.array([self.pos_m[0], self.pos_m[1], alt_m])

    def _kinematics(self) -> Kinematics:
        return Kinematics(
            self.speed_m_s,
            self.climb_rate_m_s,
            self.accel_m_s2,
            self.accel_z_m_s2,
            self.jerk_m_s3,
            landing=self.landing,
        )

    def _move(self, target: Array, dt: float, limits: Kinematics | None = None) -> float | None:
        """Fly the leg to ``target`` (an S-curve from rest, started when the target changes) for up to dt;
        return the time left over once the leg (settle included) is done, None while still on it."""
        leg = self._leg
        if leg is None or not np.array_equal(leg[1], target):
            d = target - self.pos_m
            kin = limits or self._kinematics()
            profile = Leg.of(math.hypot(d[0], d[1]), float(d[2]), kin, self.speed_m_s)
            leg = (self.pos_m.copy(), target.copy(), profile, 0.0)
        start, end, profile, flown = leg
        flown += dt
        if flown >= profile.duration_s:
            self.pos_m = end.copy()
            self._leg = None
            self._legs_done += 1
            return float(flown - profile.duration_s)
        self.pos_m = start + profile.fraction_at(flown) * (end - start)
        self._leg = (start, end, profile, flown)
        return None

    def _advance_item(self) -> None:
        self.current_seq += 1
        self._hold_left_s = None
        if self.current_seq >= len(self.items):
            self.current_seq = len(self.items) - 1
            self.state = MissionState.COMPLETE
            self.mode = FlightMode.LOITER

    def _reached(self, seq: int) -> None:
        if self.on_reached is not None:
            self.on_reached(seq)

    def _auto(self, dt: float) -> float:
        """Fly the current item for up to dt; return the time left over."""
        if self.state is not MissionState.ACTIVE or not self.items:
            return 0.0
        seq = self.current_seq
        it = self.items[seq]
        cmd = it.command
        if cmd == MavCmd.NAV_TAKEOFF:
            if self._hold_left_s is None and self.landed:  # spool-up on the ground first
                self._hold_left_s = self.landing.takeoff_delay_s
            if self._hold_left_s is not None and self._hold_left_s > 0:
                used = min(dt, self._hold_left_s)
                self._hold_left_s -= used
                dt -= used
                if self._hold_left_s > 0:
                    return 0.0
            left = self._move(np.array([self.pos_m[0], self.pos_m[1], it.alt_m]), dt)
            if left is None:
                return 0.0
            self._reached(seq)
            self._advance_item()
            return left
        if cmd == MavCmd.NAV_WAYPOINT:
            if self._hold_left_s is None:
                arrived = self._move(self._targets[seq], dt)
                if arrived is None:
                    return 0.0
                self._hold_left_s = max(float(it.param1), 0.0)  # the hold begins once settled
                dt = arrived
            used = min(dt, self._hold_left_s)
            self._hold_left_s -= used
            if self._hold_left_s <= 0:
                self._reached(seq)  # completed: after the hold, as ArduCopter reports it
                self._advance_item()
                return dt - used
            return 0.0
        if cmd == MavCmd.DO_CHANGE_SPEED:
            if it.param2 > 0:
                self.speed_m_s = float(it.param2)
            self._reached(seq)
            self._advance_item()
            return dt
        if cmd == MavCmd.NAV_RETURN_TO_LAUNCH:
            if not self.rtl_in_auto:
                self._reached(seq)
                self.mode = FlightMode.RTL
                return dt
            return self._rtl_in_auto(seq, dt)
        if cmd == MavCmd.NAV_LAND:
            self._reached(seq)
            self.mode = FlightMode.LAND
            return dt
        self._advance_item()  # an item we do not fly: skip it, as autopilots skip unknown DO commands
        return dt

    def _rtl_in_auto(self, seq: int, dt: float) -> float:
        """ArduCopter's mission RTL: home at the current altitude, hover, land and disarm, then the item
        is reached and the mission complete; the mode stays AUTO."""
        if self._land_run(dt, home=True) is None:
            return 0.0
        self._reached(seq)
        self.state = MissionState.COMPLETE
        return 0.0

    def _landing_phases(self, home: bool) -> list[tuple[float, Array | None, Kinematics | None]]:
        ld = self.landing
        x, y = (0.0, 0.0) if home else (float(self.pos_m[0]), float(self.pos_m[1]))
        phases: list[tuple[float, Array | None, Kinematics | None]] = []
        alt_m = float(self.pos_m[2])
        if home:
            alt_m = rtl_altitude_m(alt_m, math.hypot(self.pos_m[0], self.pos_m[1]), ld)
            phases.append((0.0, np.array([self.pos_m[0], self.pos_m[1], alt_m]), None))
            phases.append((0.0, np.array([x, y, alt_m]), None))
            phases.append((ld.rtl_loiter_s, None, None))
        for alt, limits in descent_legs(alt_m, self._kinematics()):
            phases.append((0.0, np.array([x, y, alt]), limits))
        phases.append((ld.disarm_after_s, None, None))
        return phases

    def _land_run(self, dt: float, home: bool) -> float | None:
        """Fly the landing (home first, if ``home``) for up to dt: the time left once disarmed, None while
        still landing. A change of mode or item starts it anew from where the vehicle is."""
        key = (self.mode, self.current_seq)
        if self._phases is None or self._phases_for != key:
            self._phases, self._phases_for = self._landing_phases(home), key
        while self._phases:
            wait_s, target, limits = self._phases[0]
            if target is not None:
                left = self._move(target, dt, limits)
                if left is None:
                    return None
                dt = left
            elif dt < wait_s:
                self._phases[0] = (wait_s - dt, None, None)
                return None
            else:
                dt -= wait_s
            self._phases.pop(0)
        self._phases = self._phases_for = None
        self.armed = False
        return dt

    def step(self, dt_s: float) -> None:
        """Advance the simulation by ``dt_s`` simulated seconds."""
        if self.armed and not self.landed:
            self.flight_time_s += dt_s
        left = dt_s
        for _ in range(1000):
            if left <= 0 or not self.armed:
                break
            if self.mode is FlightMode.AUTO:
                before = (self.current_seq, self.mode, self._hold_left_s, self._legs_done)
                left = self._auto(left)
                if (self.current_seq, self.mode, self._hold_left_s, self._legs_done) == before and left > 0:
                    break
            elif self.mode is FlightMode.GUIDED and self._guided_target is not None:
                self._move(self._guided_target, left)
                break
            elif self.mode in (FlightMode.RTL, FlightMode.LAND):
                landed = self._land_run(left, home=self.mode is FlightMode.RTL) is not None
                if landed and self.state is MissionState.ACTIVE:
                    self.state = MissionState.COMPLETE
                break
            else:
                break
