"""The built-in fake vehicle: a MAVLink 2 autopilot (ArduPilot or PX4 dialect) that flies kinematically.

It sends HEARTBEAT (component 1) at 1 Hz and, as ArduCopter does, no telemetry stream until a ground
station asks (MAV_CMD_SET_MESSAGE_INTERVAL or REQUEST_DATA_STREAM; the PX4 dialect streams by default):
SYS_STATUS, GPS_RAW_INT, GLOBAL_POSITION_INT, MISSION_CURRENT, EKF_STATUS_REPORT, EXTENDED_SYS_STATE,
SYSTEM_TIME. Until ``ready_after_s`` it has no position estimate: GLOBAL_POSITION_INT at 0,0, no GPS
fix, EKF flags without a position, pre-arm checks failing; arming and the modes that need a position
are refused, with the reason as STATUSTEXT. It answers AUTOPILOT_VERSION (with the MISSION_INT
capability), HOME_POSITION, the mission protocol, arming, modes, MISSION_START, MISSION_SET_CURRENT,
take-off, RTL and land, and ignores messages addressed to other systems.
All timing is the event loop's clock, so a test may run it on a virtual clock (``aoa_rescue.vclock``);
``speedup`` runs the flight that much faster than the loop's time. Faults: ``loss`` drops datagrams both
ways; :attr:`FakeVehicle.answering` = False makes it fall silent; with a signing key it drops unsigned or
badly signed messages. Position listeners (the ToA sensor) get every physics step.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from aoa_rescue.geodesy import enu_to_geodetic
from aoa_rescue.link.errors import MavResult
from aoa_rescue.link.health import EKF_CONST_POS_MODE, EKF_NEEDED, PREARM_CHECK, TELEMETRY
from aoa_rescue.link.transport import MavEndpoint, Message
from aoa_rescue.plan.missions.items import MAV_AUTOPILOT, Frame, MavCmd, MissionItem, e7
from aoa_rescue.plan.scenario import Autopilot
from aoa_rescue.simulation.autopilot.config import FakeVehicleConfig, Position, SimClock
from aoa_rescue.simulation.autopilot.flight import Flight, FlightMode, MissionState
from aoa_rescue.simulation.autopilot.mission_server import MissionServer
from aoa_rescue.simulation.autopilot.storage import kept_item

__all__ = ["FakeVehicle", "FakeVehicleConfig", "Position", "SimClock"]

log = logging.getLogger(__name__)

MAV_TYPE_QUADROTOR = 2
CAP_MISSION_FLOAT, CAP_MISSION_INT, CAP_COMMAND_INT, CAP_MAVLINK2 = 1, 4, 8, 8192
_AP_MODES = {
    FlightMode.STABILIZE: 0,
    FlightMode.AUTO: 3,
    FlightMode.GUIDED: 4,
    FlightMode.LOITER: 5,
    FlightMode.RTL: 6,
    FlightMode.LAND: 9,
}
_PX4_MODES = {
    FlightMode.STABILIZE: (1, 0),
    FlightMode.GUIDED: (4, 2),
    FlightMode.LOITER: (4, 3),
    FlightMode.AUTO: (4, 4),
    FlightMode.RTL: (4, 5),
    FlightMode.LAND: (4, 6),
}
MAX_SIM_STEP_S = 0.25  # simulated seconds per physics sub-step, however late the loop wakes
# in a fleet (one shared simulated clock) GLOBAL_POSITION_INT goes out on this grid of simulated time,
# every sample of it, whatever the speed-up and however late the loop wakes: what the agents make of the
# position stream is then the same at any speed-up (``simfleet``)
FLEET_POSITION_GRID_S = 0.1
SYSTEM_TIME_ID = 2
# shortest real period of a stream when a speed-up shortens it: position and mission progress, the rest
FAST_STREAM_FLOOR_S, SLOW_STREAM_FLOOR_S = 0.02, 0.25
DISARM_DELAY_S = 10.0  # ArduCopter's DISARM_DELAY: armed on the ground without taking off
# REQUEST_DATA_STREAM groups (ArduPilot's): MAV_DATA_STREAM id → the message ids it turns on
_STREAM_GROUPS = {2: (1, 24, 42, 245), 6: (33,), 12: (2, 193)}
_ALL_STREAMED = tuple(sorted({i for ids in _STREAM_GROUPS.values() for i in ids}))
_NEEDS_POSITION = {FlightMode.AUTO, FlightMode.GUIDED, FlightMode.LOITER, FlightMode.RTL}
MAV_SEVERITY_CRITICAL = 2
PHYSICS_PERIOD_S = 0.02


def _px4_custom(main: int, sub: int) -> int:
    return (main << 16) | (sub << 24)


class FakeVehicle:
    """One simulated autopilot on one MAVLink endpoint (see the module docstring)."""

    def __init__(self, config: FakeVehicleConfig) -> None:
        self.config = config
        self.link = MavEndpoint(
            config.link,
            sysid=config.sysid,
            compid=1,
            signing_key=config.signing_key,
            loss=config.loss,
            seed=config.seed,
        )
        self.flight = Flight(
            config.home_lat_deg,
            config.home_lon_deg,
            config.speed_m_s,
            config.climb_rate_m_s,
            first_seq=1 if config.autopilot is Autopilot.ARDUPILOT else 0,
            on_reached=self._reached,
            accel_m_s2=config.accel_m_s2,
            accel_z_m_s2=config.accel_z_m_s2,
            jerk_m_s3=config.jerk_m_s3,
            rtl_in_auto=config.autopilot is Autopilot.ARDUPILOT,
            landing=config.landing,
        )
        self.mission = MissionServer(
            self._send, self.link.mav, config.autopilot, self._home_item, self._mission_loaded
        )
        self.answering = True
        self.t_sim_s = 0.0
        self.reached: list[int] = []
        self._listeners: list[Callable[[Position], None]] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._t0 = 0.0
        self._epoch = 0.0
        # message id → period (s); ArduPilot streams nothing until asked, PX4 streams by default
        self.intervals: dict[int, float] = (
            {} if self.ardupilot else dict(TELEMETRY.values()) | {SYSTEM_TIME_ID: 1.0}
        )
        self._due: dict[int, float] = {}
        self._idle_armed_s = 0.0
        self._vel_enu = (0.0, 0.0, 0.0)
        self._utc_at_boot_s = 0.0
        self._grid_pos: np.ndarray | None = None  # the position at the last grid sample (a fleet)
        self.on_grid = False  # a fleet's running clock: positions go out on its grid only

    @property
    def sysid(self) -> int:
        """The vehicle's system id."""
        return self.config.sysid

    @property
    def started(self) -> bool:
        """Armed and flying its mission in AUTO (or about to: a fleet's clock may still stand still)."""
        f = self.flight
        return f.armed and f.mode is FlightMode.AUTO and f.state is MissionState.ACTIVE

    @property
    def ardupilot(self) -> bool:
        """True for the ArduPilot dialect."""
        return self.config.autopilot is Autopilot.ARDUPILOT

    def add_position_listener(self, listener: Callable[[Position], None]) -> None:
        """Call ``listener`` after every physics step."""
        self._listeners.append(listener)

    # --- lifetime ------------------------------------------------------------------------------------

    async def __aenter__(self) -> FakeVehicle:
        await self.link.open()
        loop = asyncio.get_running_loop()
        self._t0 = loop.time()
        self._utc_at_boot_s = time.time()
        self._epoch = self.config.epoch_s if self.config.epoch_s is not None else self._t0
        ready = self.config.ready_after_s
        self.mission.ready_at_s = self._t0 + (ready if ready is not None else 2.4 if self.ardupilot else 0.0)
        self.link.add_handler(self._on_message)
        self._boot_sim_s = self.config.clock.t_s if self.config.clock is not None else 0.0
        parts: list[tuple[str, Any]] = [
            ("heartbeat", self._every(1.0, self._heartbeat)),
            ("telemetry", self._every(0.02, self._streams)),
        ]
        if self.config.clock is None:
            parts.append(("physics", self._physics()))
        for name, coro in parts:
            self._tasks.append(loop.create_task(coro, name=f"fake vehicle {self.sysid} {name}"))
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.mission.close()
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        self.link.close()

    async def run_forever(self) -> None:
        """For the CLI: serve until cancelled."""
        async with self:
            await asyncio.Event().wait()

    # --- sending -------------------------------------------------------------------------------------

    def _send(self, msg: Message, to_sysid: int | None = None) -> None:
        if self.answering:
            self.link.send(msg, to_sysid)

    def _sim_since_boot_s(self) -> float:
        """Simulated seconds since this vehicle started (its boot clock runs at the speed-up)."""
        if self.config.clock is not None:
            return self.config.clock.t_s - self._boot_sim_s
        return (asyncio.get_running_loop().time() - self._t0) * self.config.speedup

    def _rate(self) -> float:
        """Simulated seconds per loop second now: a fleet's paced clock, or the configured speed-up."""
        return self.config.clock.rate if self.config.clock is not None else self.config.speedup

    def _boot_ms(self) -> int:
        return int(self._sim_since_boot_s() * 1000) & 0xFFFFFFFF

    def _unix_us(self) -> int:
        """GNSS time as the vehicle knows it: the fleet's simulated clock (``utc_epoch_s`` + speed-up × the
        loop time since ``epoch_s``), or alone the wall clock at boot plus simulated time since."""
        cfg = self.config
        if cfg.clock is not None:
            return int(cfg.clock.unix_s * 1e6)
        if cfg.utc_epoch_s is not None and cfg.epoch_s is not None:
            now = asyncio.get_running_loop().time()
            return int((cfg.utc_epoch_s + (now - cfg.epoch_s) * cfg.speedup) * 1e6)
        return int((self._utc_at_boot_s + self._sim_since_boot_s()) * 1e6)

    def _custom_mode(self) -> int:
        if self.ardupilot:
            return _AP_MODES[self.flight.mode]
        return _px4_custom(*_PX4_MODES[self.flight.mode])

    def _heartbeat(self) -> None:
        f = self.flight
        base = (
            1
            | 16
            | (128 if f.armed else 0)
            | (4 if f.mode is FlightMode.AUTO else 0)
            | (8 if f.mode in (FlightMode.GUIDED, FlightMode.AUTO, FlightMode.LOITER) else 0)
        )
        state = 4 if f.armed else 3
        self._send(
            self.link.mav.heartbeat_encode(
                MAV_TYPE_QUADROTOR, MAV_AUTOPILOT[self.config.autopilot], base, self._custom_mode(), state
            )
        )

    def geodetic(self) -> tuple[float, float, float]:
        """Current latitude, longitude (deg) and altitude above home (m)."""
        e, n, u = self.flight.pos_m
        lat, lon, _ = enu_to_geodetic(e, n, 0.0, self.config.home_lat_deg, self.config.home_lon_deg)
        return float(lat), float(lon), float(u)

    def _position(
        self, boot_ms: int | None = None, vel_ned: tuple[float, float, float] | None = None
    ) -> None:
        lat, lon, alt = self.geodetic()
        la, lo = (e7(lat), e7(lon)) if self._ready() else (0, 0)  # as ArduCopter: 0,0 before the EKF has one
        self._send(
            self.link.mav.global_position_int_encode(
                self._boot_ms() if boot_ms is None else boot_ms,
                la,
                lo,
                int(alt * 1000),
                int(alt * 1000),
                *(round(v * 100) for v in (self._velocity_ned() if vel_ned is None else vel_ned)),
                65535,
            )
        )

    def _gps_raw(self) -> None:
        lat, lon, alt = self.geodetic()
        fix = 3 if self._ready() else 1
        self._send(
            self.link.mav.gps_raw_int_encode(
                self._unix_us(),
                fix,
                e7(lat),
                e7(lon),
                int(alt * 1000),
                80,
                120,
                0,
                65535,
                12 if fix == 3 else 0,
            )
        )

    def _ekf_status(self) -> None:
        flags = EKF_NEEDED | 4 | 8 if self._ready() else 1 | EKF_CONST_POS_MODE
        self._send(self.link.mav.ekf_status_report_encode(flags, 0.1, 0.1, 0.1, 0.1, 0.0))

    def _extended_sys_state(self) -> None:
        landed = 1 if self.flight.landed else 2  # MAV_LANDED_STATE_ON_GROUND, _IN_AIR
        self._send(self.link.mav.extended_sys_state_encode(0, landed))

    def _system_time(self) -> None:
        boot_ms = self._boot_ms()
        clock = self.config.clock
        if clock is not None:  # one instant for both: GNSS time of this very boot millisecond
            unix_us = round((clock.utc_epoch_s + self._boot_sim_s) * 1e6) + boot_ms * 1000
        else:
            unix_us = self._unix_us()
        self._send(self.link.mav.system_time_encode(unix_us, boot_ms))

    def _velocity_ned(self) -> tuple[float, float, float]:
        """North, East, Down velocity (m/s) over the last physics step."""
        ve, vn, vu = self._vel_enu
        return float(vn), float(ve), float(-vu)

    def _streams(self) -> None:
        """Send each message whose interval has come round (``intervals``: what the ground asked for)."""
        now = asyncio.get_running_loop().time()
        senders: dict[int, Callable[[], None]] = {
            1: self._sys_status,
            2: self._system_time,
            24: self._gps_raw,
            33: (lambda: None) if self.on_grid else self._position,  # a fleet's running clock: on its grid
            42: self._mission_current,
            193: self._ekf_status,
            245: self._extended_sys_state,
        }
        for msg_id, period in list(self.intervals.items()):
            if now >= self._due.get(msg_id, 0.0):
                # periods are in the vehicle's (simulated) time, within what the loop can send
                floor = FAST_STREAM_FLOOR_S if msg_id in (33, 42) else SLOW_STREAM_FLOOR_S
                self._due[msg_id] = now + max(period / self._rate(), min(period, floor))
                senders.get(msg_id, lambda: None)()

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: −1 stops, 0 the default rate, else the period in µs."""
        if msg_id not in _ALL_STREAMED:
            return MavResult.UNSUPPORTED
        if interval_us < 0:
            self.intervals.pop(msg_id, None)
        else:
            default = next((p for i, p in TELEMETRY.values() if i == msg_id), 1.0)
            self.intervals[msg_id] = default if interval_us == 0 else max(interval_us / 1e6, 0.01)
        return MavResult.ACCEPTED

    def _request_data_stream(self, msg: Message) -> None:
        """REQUEST_DATA_STREAM (the older way): a group of messages at a rate, or stopped."""
        stream, rate, start = int(msg.req_stream_id), int(msg.req_message_rate), int(msg.start_stop)
        ids = _ALL_STREAMED if stream == 0 else _STREAM_GROUPS.get(stream, ())
        for i in ids:
            if start and rate > 0:
                self.intervals[i] = 1.0 / rate
            else:
                self.intervals.pop(i, None)

    def _ready(self) -> bool:
        """Past the boot time it needs for a position estimate (``ready_after_s``)."""
        return asyncio.get_running_loop().time() >= self.mission.ready_at_s

    def _mission_loaded(self, items: list[MissionItem], current: int | None) -> None:
        """A mission stored (``Flight.load`` says what a running mission does with it)."""
        if self.flight.load(items, current) and self.config.autopilot is Autopilot.ARDUPILOT:
            for _ in items[1:]:  # recorded: once per item written after home
                self.statustext(MAV_SEVERITY_CRITICAL, "Auto mission changed, restarted command")

    def statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT to the ground station (at most 50 characters, as MAVLink carries)."""
        self._send(self.link.mav.statustext_encode(severity, text[:50].encode()))

    def _mission_current(self) -> None:
        f = self.flight
        # ArduPilot's total leaves the home item out (recorded: 6 items uploaded, ``total: 5``)
        total = max(len(f.items) - 1, 0) if self.ardupilot else len(f.items)
        self._send(self.link.mav.mission_current_encode(f.current_seq, total, int(f.state), 0))

    def _sys_status(self) -> None:
        f = self.flight
        remaining = max(0, 100 - int(100 * f.flight_time_s / self.config.endurance_s))
        sensors = 0x20 | 0x8 | 0x1 | PREARM_CHECK
        health = sensors if self._ready() else sensors & ~PREARM_CHECK
        self._send(
            self.link.mav.sys_status_encode(
                sensors, sensors, health, 200, 12600 - remaining * 10, -1, remaining, 0, 0, 0, 0, 0, 0
            )
        )

    def _home_item(self) -> MissionItem:
        """ArduPilot's seq 0: the home it holds, its altitude AMSL through AP_Mission's centimetres."""
        home = MissionItem(
            MavCmd.NAV_WAYPOINT,
            Frame.GLOBAL,
            lat_e7=e7(self.config.home_lat_deg),
            lon_e7=e7(self.config.home_lon_deg),
            alt_m=self.config.home_alt_amsl_m,
        )
        return kept_item(home, Autopilot.ARDUPILOT)

    def _home_position(self) -> None:
        la, lo = e7(self.config.home_lat_deg), e7(self.config.home_lon_deg)
        alt_mm = round(self.config.home_alt_amsl_m * 1000.0)
        self._send(
            self.link.mav.home_position_encode(
                la, lo, alt_mm, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0
            )
        )

    def _autopilot_version(self) -> None:
        caps = CAP_MISSION_FLOAT | CAP_MISSION_INT | CAP_COMMAND_INT | CAP_MAVLINK2
        # the firmware it behaves as: ArduCopter 4.7.0-dev (recorded: 0x04070000), PX4 1.15.0 official
        version = 0x04070000 if self.ardupilot else 0x010F00FF
        self._send(
            self.link.mav.autopilot_version_encode(
                caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid, [0] * 18
            )
        )

    def _reached(self, seq: int) -> None:
        self.reached.append(seq)
        self._send(self.link.mav.mission_item_reached_encode(seq))

    # --- periodic tasks ------------------------------------------------------------------------------

    async def _every(self, period_s: float, action: Callable[[], None]) -> None:
        while True:
            action()
            await asyncio.sleep(period_s)

    async def _physics(self) -> None:
        loop = asyncio.get_running_loop()
        last = loop.time()
        while True:
            await asyncio.sleep(PHYSICS_PERIOD_S)
            now = loop.time()
            self.step((now - last) * self.config.speedup, t_end_s=(now - self._epoch) * self.config.speedup)
            last = now

    def step(self, dt_s: float, t_end_s: float | None = None) -> None:
        """Advance the physics by ``dt_s`` simulated seconds, in sub-steps of at most ``MAX_SIM_STEP_S`` (a
        starved event loop must not let a vehicle fly through a whole hover in one step unseen); ``t_end_s``
        is the simulated time reached (default: the fleet clock's). In a fleet the step also stops at every
        point of the position grid passed (``FLEET_POSITION_GRID_S``) and sends that sample."""
        if t_end_s is None:
            t_end_s = self.config.clock.t_s if self.config.clock is not None else self.t_sim_s + dt_s
        t = t_end_s - dt_s
        if self.on_grid and dt_s > 0:
            g = FLEET_POSITION_GRID_S
            k = math.floor((t - self._boot_sim_s) / g + 1e-9) + 1
            while (tg := self._boot_sim_s + k * g) <= t_end_s + 1e-9:
                self._step_to(tg - t, tg)
                t = tg
                self._grid_sample(k)
                k += 1
        self._step_to(t_end_s - t, t_end_s)

    def _step_to(self, dt_s: float, t_end_s: float) -> None:
        if dt_s <= 0:
            return
        n = max(1, math.ceil(dt_s / MAX_SIM_STEP_S))
        for i in range(1, n + 1):
            before = self.flight.pos_m.copy()
            self.flight.step(dt_s / n)
            self._disarm_if_idle(dt_s / n)
            d = (self.flight.pos_m - before) / (dt_s / n)
            self._vel_enu = (float(d[0]), float(d[1]), float(d[2]))
            self.t_sim_s = t_end_s - dt_s * (n - i) / n
            self._notify()

    def _grid_sample(self, k: int) -> None:
        """The position at grid point k since boot, with the velocity over the grid interval before it
        (a fixed interval: the same at any speed-up)."""
        pos = self.flight.pos_m.copy()
        prev = self._grid_pos if self._grid_pos is not None else pos
        self._grid_pos = pos
        v = (pos - prev) / FLEET_POSITION_GRID_S
        if 33 in self.intervals:
            self._position(
                round(k * FLEET_POSITION_GRID_S * 1000) & 0xFFFFFFFF, (float(v[1]), float(v[0]), float(-v[2]))
            )

    def _disarm_if_idle(self, dt_s: float) -> None:
        """ArduCopter disarms an armed copter that has not taken off within ``DISARM_DELAY`` (10 s)."""
        f = self.flight
        taking_off = (f.mode is FlightMode.AUTO and f.state is MissionState.ACTIVE) or (
            f.mode is FlightMode.GUIDED and f._guided_target is not None and f._guided_target[2] > 0
        )
        if not (self.ardupilot and f.armed and f.landed and not taking_off):
            self._idle_armed_s = 0.0
            return
        self._idle_armed_s += dt_s
        if self._idle_armed_s >= DISARM_DELAY_S:
            f.armed = False
            self._idle_armed_s = 0.0
            self.statustext(6, "Disarming: not flying")

    def _notify(self) -> None:
        """Tell the position listeners (the simulated sensors) where the vehicle is and whether it holds."""
        if not self._listeners:
            return
        lat, lon, alt = self.geodetic()
        f = self.flight
        holding = f.mode is FlightMode.AUTO and f._hold_left_s is not None
        hover = f.current_seq if holding else None
        since = None
        if holding and f._hold_left_s is not None:
            since = self.t_sim_s - (float(f.items[f.current_seq].param1) - f._hold_left_s)
        pos = Position(self.t_sim_s, lat, lon, alt, hover, since)
        for cb in self._listeners:
            cb(pos)

    # --- receiving -----------------------------------------------------------------------------------

    def _on_message(self, msg: Message) -> None:
        if not self.answering:
            return
        own = msg.get_srcSystem() == self.sysid and msg.get_srcComponent() != 1
        if own and msg.get_type() in ("HEARTBEAT", "STATUSTEXT"):
            # a companion computer of ours (the onboard agent): route its heartbeat and STATUSTEXT to the
            # ground stations, as ArduPilot routes between its ports
            self.link.forward(msg)
        if getattr(msg, "target_system", 0) not in (0, self.sysid):
            return
        if getattr(msg, "target_component", 0) not in (0, 1):
            return
        t = msg.get_type()
        if t.startswith("MISSION_") and self.mission.handle(msg):
            return
        if t == "MISSION_SET_CURRENT":
            self.flight.set_current(int(msg.seq))
            self._mission_current()
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg)
        elif t == "SET_MODE":
            self._set_mode_custom(int(msg.custom_mode))
        elif t == "REQUEST_DATA_STREAM":
            self._request_data_stream(msg)

    def _command_ack(self, msg: Message, result: int) -> None:
        self._send(
            self.link.mav.command_ack_encode(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            ),
            msg.get_srcSystem(),
        )

    def _mode_of(self, custom: int, sub: int | None = None) -> FlightMode | None:
        if self.ardupilot:
            return next((m for m, c in _AP_MODES.items() if c == custom), None)
        main, sub_mode = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
        if sub is not None:
            main, sub_mode = custom, sub
        return next((m for m, (a, b) in _PX4_MODES.items() if (a, b) == (main, sub_mode)), None)

    def _set_mode_custom(self, custom: int, sub: int | None = None) -> int:
        mode = self._mode_of(custom, sub)
        if mode is None:
            return MavResult.UNSUPPORTED
        if mode in _NEEDS_POSITION and not self._ready() and self.ardupilot:
            self.statustext(MAV_SEVERITY_CRITICAL, f"Mode change to {mode.name} failed: requires position")
            return MavResult.FAILED
        if mode is FlightMode.AUTO:
            if not self.flight.items:
                return MavResult.DENIED
            self.flight.start_mission()
            if not self.flight.armed:
                self.flight.mode = FlightMode.AUTO
        else:
            self.flight.mode = mode
        return MavResult.ACCEPTED

    def _command(self, msg: Message) -> None:
        cmd = int(msg.command)
        p: list[Any] = [msg.param1, msg.param2, msg.param3, msg.param4]
        result: int = MavResult.ACCEPTED
        f = self.flight
        if cmd == 400:  # MAV_CMD_COMPONENT_ARM_DISARM
            if p[0] >= 0.5 and not f.armed and p[1] != 21196 and not self._ready():
                # as ArduCopter: the reason goes out as STATUSTEXT, the ACK only says FAILED
                self.statustext(MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate")
                result = MavResult.FAILED
            elif p[0] >= 0.5:
                f.armed = True
            elif f.landed or p[1] == 21196:  # 21196: forced disarm
                f.armed = False
            else:
                result = MavResult.DENIED
        elif cmd == 176:  # MAV_CMD_DO_SET_MODE
            result = self._set_mode_custom(int(p[1]), None if self.ardupilot else int(p[2]))
        elif cmd == 300:  # MAV_CMD_MISSION_START
            if not f.items:
                result = MavResult.DENIED
            elif not f.armed:
                result = MavResult.FAILED
            else:
                first = int(p[0]) if p[0] else None
                f.start_mission(first)
        elif cmd == int(MavCmd.NAV_TAKEOFF):
            alt = float(msg.param7 if msg.get_type() == "COMMAND_LONG" else msg.z)
            result = MavResult.ACCEPTED if f.armed and alt > 0 else MavResult.DENIED
            if result == MavResult.ACCEPTED:
                f.takeoff(alt)
        elif cmd == int(MavCmd.NAV_RETURN_TO_LAUNCH):
            f.mode = FlightMode.RTL
        elif cmd == int(MavCmd.NAV_LAND):
            f.mode = FlightMode.LAND
        elif cmd == 252:  # MAV_CMD_OVERRIDE_GOTO: param1 0 = hold
            f.mode = FlightMode.LOITER
        elif cmd in (512, 520):  # MAV_CMD_REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES
            self._command_ack(msg, MavResult.ACCEPTED)
            wanted = int(p[0]) if cmd == 512 else 148
            {
                148: self._autopilot_version,
                242: self._home_position,
                0: self._heartbeat,
                33: (lambda: None)
                if self.on_grid
                else self._position,  # a fleet's running clock: on its grid
                42: self._mission_current,
                1: self._sys_status,
            }.get(wanted, lambda: None)()
            return
        elif cmd == 224:  # MAV_CMD_DO_SET_MISSION_CURRENT: as recorded, the ACK, then MISSION_CURRENT
            if not 0 <= int(p[0]) < len(f.items):
                result = MavResult.DENIED
            else:
                self._command_ack(msg, MavResult.ACCEPTED)
                f.set_current(int(p[0]))
                self._mission_current()
                return
        elif cmd == 511:  # MAV_CMD_SET_MESSAGE_INTERVAL
            result = self._set_interval(int(p[0]), float(p[1]))
        elif cmd in (519, 410):  # REQUEST_PROTOCOL_VERSION, GET_HOME_POSITION
            if cmd == 410:
                self._home_position()
        else:
            result = MavResult.UNSUPPORTED
        self._command_ack(msg, result)
        if f.state is MissionState.COMPLETE and f.landed:
            f.armed = False
