"""What a fake vehicle says: its boot and GNSS clocks (``BootClock``) and every message it sends, unasked
(HEARTBEAT; the PX4 dialect's default streams) or at the intervals a ground station asked for
(``Telemetry.streams``), each encoded as the autopilot it stands for encodes it (recorded on ArduCopter
SITL: 0,0 positions before the EKF has one, ``total`` without the home item, the firmware version)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from aoa_rescue.geodesy import enu_to_geodetic
from aoa_rescue.link.errors import MavResult
from aoa_rescue.link.health import EKF_CONST_POS_MODE, EKF_NEEDED, PREARM_CHECK, TELEMETRY
from aoa_rescue.link.transport import Message
from aoa_rescue.plan.missions.items import MAV_AUTOPILOT, e7
from aoa_rescue.plan.scenario import Autopilot
from aoa_rescue.simulation.autopilot.config import FakeVehicleConfig
from aoa_rescue.simulation.autopilot.flight import Flight, FlightMode

__all__ = ["AP_MODES", "FLEET_POSITION_GRID_S", "PX4_MODES", "BootClock", "Telemetry"]

MAV_TYPE_QUADROTOR = 2
CAP_MISSION_FLOAT, CAP_MISSION_INT, CAP_COMMAND_INT, CAP_MAVLINK2 = 1, 4, 8, 8192
AP_MODES = {
    FlightMode.STABILIZE: 0,
    FlightMode.AUTO: 3,
    FlightMode.GUIDED: 4,
    FlightMode.LOITER: 5,
    FlightMode.RTL: 6,
    FlightMode.LAND: 9,
}
PX4_MODES = {
    FlightMode.STABILIZE: (1, 0),
    FlightMode.GUIDED: (4, 2),
    FlightMode.LOITER: (4, 3),
    FlightMode.AUTO: (4, 4),
    FlightMode.RTL: (4, 5),
    FlightMode.LAND: (4, 6),
}
# in a fleet (one shared simulated clock) GLOBAL_POSITION_INT goes out on this grid of simulated time,
# every sample of it, whatever the speed-up and however late the loop wakes: what the agents make of the
# position stream is then the same at any speed-up (``simfleet``)
FLEET_POSITION_GRID_S = 0.1
SYSTEM_TIME_ID = 2
# shortest real period of a stream when a speed-up shortens it: position and mission progress, the rest
FAST_STREAM_FLOOR_S, SLOW_STREAM_FLOOR_S = 0.02, 0.25
# REQUEST_DATA_STREAM groups (ArduPilot's): MAV_DATA_STREAM id → the message ids it turns on
STREAM_GROUPS = {2: (1, 24, 42, 245), 6: (33,), 12: (2, 193)}
ALL_STREAMED = tuple(sorted({i for ids in STREAM_GROUPS.values() for i in ids}))


def px4_custom(main: int, sub: int) -> int:
    """PX4's custom mode word of a main and sub mode."""
    return (main << 16) | (sub << 24)


class BootClock:
    """A fake vehicle's clocks: time since boot (at the speed-up, or a fleet's shared clock) and GNSS
    time. ``boot`` starts them (when the vehicle opens its link)."""

    def __init__(self, config: FakeVehicleConfig) -> None:
        self.config = config
        self.t0 = 0.0  # loop time at boot
        self.boot_sim_s = 0.0  # a fleet clock's simulated time at boot
        self.utc_at_boot_s = 0.0

    def boot(self, loop_time_s: float) -> None:
        """The vehicle boots now."""
        self.t0, self.utc_at_boot_s = loop_time_s, time.time()
        self.boot_sim_s = self.config.clock.t_s if self.config.clock is not None else 0.0

    def since_boot_s(self) -> float:
        """Simulated seconds since this vehicle started (its boot clock runs at the speed-up)."""
        if self.config.clock is not None:
            return self.config.clock.t_s - self.boot_sim_s
        return (asyncio.get_running_loop().time() - self.t0) * self.config.speedup

    def rate(self) -> float:
        """Simulated seconds per loop second now: a fleet's paced clock, or the configured speed-up."""
        return self.config.clock.rate if self.config.clock is not None else self.config.speedup

    def boot_ms(self) -> int:
        """Milliseconds since boot, as MAVLink's ``time_boot_ms`` wraps them."""
        return int(self.since_boot_s() * 1000) & 0xFFFFFFFF

    def unix_us(self) -> int:
        """GNSS time as the vehicle knows it: the fleet's simulated clock (``utc_epoch_s`` + speed-up × the
        loop time since ``epoch_s``), or alone the wall clock at boot plus simulated time since."""
        cfg = self.config
        if cfg.clock is not None:
            return int(cfg.clock.unix_s * 1e6)
        if cfg.utc_epoch_s is not None and cfg.epoch_s is not None:
            now = asyncio.get_running_loop().time()
            return int((cfg.utc_epoch_s + (now - cfg.epoch_s) * cfg.speedup) * 1e6)
        return int((self.utc_at_boot_s + self.since_boot_s()) * 1e6)


class Telemetry:
    """Every message a fake vehicle sends (module docstring). ``send`` puts one on the link (it is
    silent when the vehicle is); ``ready`` says the position estimate is there; ``intervals`` is what
    the ground asked for (message id → period, s); ``on_grid``: a fleet's running clock sends positions
    on its grid only (``grid_sample``)."""

    def __init__(
        self,
        config: FakeVehicleConfig,
        flight: Flight,
        mav: Any,
        send: Callable[[Message], None],
        clock: BootClock,
        ready: Callable[[], bool],
    ) -> None:
        self.config, self.flight, self.send = config, flight, send
        self.mav: Any = mav  # the link's MAVLink encoder (pymavlink's, untyped)
        self.clock, self.ready = clock, ready
        self.ardupilot = config.autopilot is Autopilot.ARDUPILOT
        # ArduPilot streams nothing until asked, PX4 streams by default
        self.intervals: dict[int, float] = (
            {} if self.ardupilot else dict(TELEMETRY.values()) | {SYSTEM_TIME_ID: 1.0}
        )
        self._due: dict[int, float] = {}
        self.vel_enu = (0.0, 0.0, 0.0)  # over the last physics step
        self.on_grid = False
        self._grid_pos: np.ndarray | None = None  # the position at the last grid sample (a fleet)

    def geodetic(self) -> tuple[float, float, float]:
        """Current latitude, longitude (deg) and altitude above home (m)."""
        e, n, u = self.flight.pos_m
        lat, lon, _ = enu_to_geodetic(e, n, 0.0, self.config.home_lat_deg, self.config.home_lon_deg)
        return float(lat), float(lon), float(u)

    def custom_mode(self) -> int:
        """The flight mode as the dialect's HEARTBEAT ``custom_mode`` says it."""
        if self.ardupilot:
            return AP_MODES[self.flight.mode]
        return px4_custom(*PX4_MODES[self.flight.mode])

    # --- the streams ---------------------------------------------------------------------------------

    def streams(self) -> None:
        """Send each message whose interval has come round (``intervals``: what the ground asked for)."""
        now = asyncio.get_running_loop().time()
        senders: dict[int, Callable[[], None]] = {
            1: self.sys_status,
            2: self.system_time,
            24: self.gps_raw,
            33: self._position_now,
            42: self.mission_current,
            193: self.ekf_status,
            245: self.extended_sys_state,
        }
        for msg_id, period in list(self.intervals.items()):
            if now >= self._due.get(msg_id, 0.0):
                # periods are in the vehicle's (simulated) time, within what the loop can send
                floor = FAST_STREAM_FLOOR_S if msg_id in (33, 42) else SLOW_STREAM_FLOOR_S
                self._due[msg_id] = now + max(period / self.clock.rate(), min(period, floor))
                senders.get(msg_id, lambda: None)()

    def set_interval(self, msg_id: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: −1 stops, 0 the default rate, else the period in µs."""
        if msg_id not in ALL_STREAMED:
            return MavResult.UNSUPPORTED
        if interval_us < 0:
            self.intervals.pop(msg_id, None)
        else:
            default = next((p for i, p in TELEMETRY.values() if i == msg_id), 1.0)
            self.intervals[msg_id] = default if interval_us == 0 else max(interval_us / 1e6, 0.01)
        return MavResult.ACCEPTED

    def request_data_stream(self, msg: Message) -> None:
        """REQUEST_DATA_STREAM (the older way): a group of messages at a rate, or stopped."""
        stream, rate, start = int(msg.req_stream_id), int(msg.req_message_rate), int(msg.start_stop)
        ids = ALL_STREAMED if stream == 0 else STREAM_GROUPS.get(stream, ())
        for i in ids:
            if start and rate > 0:
                self.intervals[i] = 1.0 / rate
            else:
                self.intervals.pop(i, None)

    def grid_sample(self, k: int) -> None:
        """The position at grid point k since boot, with the velocity over the grid interval before it
        (a fixed interval: the same at any speed-up)."""
        pos = self.flight.pos_m.copy()
        prev = self._grid_pos if self._grid_pos is not None else pos
        self._grid_pos = pos
        v = (pos - prev) / FLEET_POSITION_GRID_S
        if 33 in self.intervals:
            self.position(
                round(k * FLEET_POSITION_GRID_S * 1000) & 0xFFFFFFFF, (float(v[1]), float(v[0]), float(-v[2]))
            )

    def requested(self, msg_id: int) -> Callable[[], None]:
        """What MAV_CMD_REQUEST_MESSAGE for ``msg_id`` sends (nothing for one it does not know)."""
        return {
            148: self.autopilot_version,
            242: self.home_position,
            0: self.heartbeat,
            33: self._position_now,
            42: self.mission_current,
            1: self.sys_status,
        }.get(msg_id, lambda: None)

    # --- the messages --------------------------------------------------------------------------------

    def heartbeat(self) -> None:
        """HEARTBEAT (1 Hz): armed, the mode flags and the dialect's custom mode."""
        f = self.flight
        base = (
            1
            | 16
            | (128 if f.armed else 0)
            | (4 if f.mode is FlightMode.AUTO else 0)
            | (8 if f.mode in (FlightMode.GUIDED, FlightMode.AUTO, FlightMode.LOITER) else 0)
        )
        state = 4 if f.armed else 3
        autopilot = MAV_AUTOPILOT[self.config.autopilot]
        self.send(self.mav.heartbeat_encode(MAV_TYPE_QUADROTOR, autopilot, base, self.custom_mode(), state))

    def position(self, boot_ms: int | None = None, vel_ned: tuple[float, float, float] | None = None) -> None:
        """GLOBAL_POSITION_INT: 0,0 before the EKF has a position, as ArduCopter sends it."""
        lat, lon, alt = self.geodetic()
        la, lo = (e7(lat), e7(lon)) if self.ready() else (0, 0)
        vel = self.velocity_ned() if vel_ned is None else vel_ned
        self.send(
            self.mav.global_position_int_encode(
                self.clock.boot_ms() if boot_ms is None else boot_ms,
                la,
                lo,
                int(alt * 1000),
                int(alt * 1000),
                *(round(v * 100) for v in vel),
                65535,
            )
        )

    def _position_now(self) -> None:
        """GLOBAL_POSITION_INT now, streamed or asked for; none on a fleet's running clock (on its grid)."""
        if not self.on_grid:
            self.position()

    def velocity_ned(self) -> tuple[float, float, float]:
        """North, East, Down velocity (m/s) over the last physics step."""
        ve, vn, vu = self.vel_enu
        return float(vn), float(ve), float(-vu)

    def gps_raw(self) -> None:
        """GPS_RAW_INT: a 3D fix with 12 satellites once ready, no fix before."""
        lat, lon, alt = self.geodetic()
        fix = 3 if self.ready() else 1
        self.send(
            self.mav.gps_raw_int_encode(
                self.clock.unix_us(),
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

    def ekf_status(self) -> None:
        """EKF_STATUS_REPORT: the flags arming needs once ready, constant-position mode before."""
        flags = EKF_NEEDED | 4 | 8 if self.ready() else 1 | EKF_CONST_POS_MODE
        self.send(self.mav.ekf_status_report_encode(flags, 0.1, 0.1, 0.1, 0.1, 0.0))

    def extended_sys_state(self) -> None:
        """EXTENDED_SYS_STATE: on the ground or in the air."""
        landed = 1 if self.flight.landed else 2  # MAV_LANDED_STATE_ON_GROUND, _IN_AIR
        self.send(self.mav.extended_sys_state_encode(0, landed))

    def system_time(self) -> None:
        """SYSTEM_TIME: GNSS time and the boot clock of one instant."""
        boot_ms = self.clock.boot_ms()
        fleet = self.config.clock
        if fleet is not None:  # one instant for both: GNSS time of this very boot millisecond
            unix_us = round((fleet.utc_epoch_s + self.clock.boot_sim_s) * 1e6) + boot_ms * 1000
        else:
            unix_us = self.clock.unix_us()
        self.send(self.mav.system_time_encode(unix_us, boot_ms))

    def mission_current(self) -> None:
        """MISSION_CURRENT; ArduPilot's total leaves the home item out (recorded: 6 uploaded, ``total: 5``)."""
        f = self.flight
        total = max(len(f.items) - 1, 0) if self.ardupilot else len(f.items)
        self.send(self.mav.mission_current_encode(f.current_seq, total, int(f.state), 0))

    def sys_status(self) -> None:
        """SYS_STATUS: the battery by flight time against the endurance; pre-arm healthy once ready."""
        f = self.flight
        remaining = max(0, 100 - int(100 * f.flight_time_s / self.config.endurance_s))
        sensors = 0x20 | 0x8 | 0x1 | PREARM_CHECK
        health = sensors if self.ready() else sensors & ~PREARM_CHECK
        self.send(
            self.mav.sys_status_encode(
                sensors, sensors, health, 200, 12600 - remaining * 10, -1, remaining, 0, 0, 0, 0, 0, 0
            )
        )

    def home_position(self) -> None:
        """HOME_POSITION: the configured home, its altitude AMSL."""
        la, lo = e7(self.config.home_lat_deg), e7(self.config.home_lon_deg)
        alt_mm = round(self.config.home_alt_amsl_m * 1000.0)
        self.send(
            self.mav.home_position_encode(la, lo, alt_mm, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
        )

    def autopilot_version(self) -> None:
        """AUTOPILOT_VERSION with the MISSION_INT capability."""
        caps = CAP_MISSION_FLOAT | CAP_MISSION_INT | CAP_COMMAND_INT | CAP_MAVLINK2
        # the firmware it behaves as: ArduCopter 4.7.0-dev (recorded: 0x04070000), PX4 1.15.0 official
        version = 0x04070000 if self.ardupilot else 0x010F00FF
        self.send(
            self.mav.autopilot_version_encode(
                caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.config.sysid, [0] * 18
            )
        )
