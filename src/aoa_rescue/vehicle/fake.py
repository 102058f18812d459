"""The built-in fake vehicle: a MAVLink 2 autopilot (ArduPilot or PX4 dialect) that flies kinematically.

It sends HEARTBEAT (component 1) at 1 Hz, GLOBAL_POSITION_INT at 5 Hz, MISSION_CURRENT and SYS_STATUS at
1 Hz, answers AUTOPILOT_VERSION (with the MISSION_INT capability), HOME_POSITION, the mission protocol,
arming, modes, MISSION_START, take-off, RTL and land. It ignores messages addressed to other systems.
All timing is the event loop's clock, so a test may run it on a virtual clock (``aoa_rescue.vclock``);
``speedup`` runs the flight that much faster than the loop's time. Faults: ``loss`` drops datagrams both
ways; :attr:`FakeVehicle.answering` = False makes it fall silent; with a signing key it drops unsigned or
badly signed messages. Position listeners (the ToA sensor) get every physics step.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..geodesy import enu_to_geodetic
from ..link.errors import MavResult
from ..link.transport import MavEndpoint, Message
from ..missions.items import MAV_AUTOPILOT, Frame, MavCmd, MissionItem, e7
from ..scenario import Autopilot
from .flight import Flight, FlightMode, MissionState
from .mission_server import MissionServer

__all__ = ["FakeVehicle", "FakeVehicleConfig", "Position"]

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
MAV_SEVERITY_CRITICAL = 2
PHYSICS_PERIOD_S = 0.02


@dataclass(frozen=True)
class FakeVehicleConfig:
    """How one fake vehicle is set up (``aoa-rescue fake-vehicle`` flags)."""

    sysid: int
    link: str  # udpin:HOST:PORT (listen for the ground station) or udpout:HOST:PORT (write to it)
    home_lat_deg: float
    home_lon_deg: float
    autopilot: Autopilot = Autopilot.ARDUPILOT
    speedup: float = 1.0
    loss: float = 0.0
    seed: int = 0
    signing_key: bytes | None = None
    ready_after_s: float | None = None  # None: 2.4 s for ArduPilot (as observed), 0 for PX4
    speed_m_s: float = 5.0
    climb_rate_m_s: float = 2.5
    endurance_s: float = 1200.0
    epoch_s: float | None = None  # loop time of simulated t = 0, shared by a team's vehicles (pulse timing)


@dataclass(frozen=True)
class Position:
    """What a position listener gets: where the vehicle is, when (simulated seconds), and its hover state."""

    t_sim_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    hovering_seq: int | None
    hover_since_s: float | None = None  # simulated time the current hold began (a step can start mid-leg)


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
        )
        self.mission = MissionServer(
            self._send, self.link.mav, config.autopilot, self._home_item, self.flight.load
        )
        self.answering = True
        self.t_sim_s = 0.0
        self.reached: list[int] = []
        self._listeners: list[Callable[[Position], None]] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._t0 = 0.0
        self._epoch = 0.0

    @property
    def sysid(self) -> int:
        """The vehicle's system id."""
        return self.config.sysid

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
        self._epoch = self.config.epoch_s if self.config.epoch_s is not None else self._t0
        ready = self.config.ready_after_s
        self.mission.ready_at_s = self._t0 + (ready if ready is not None else 2.4 if self.ardupilot else 0.0)
        self.link.add_handler(self._on_message)
        for name, coro in (
            ("heartbeat", self._every(1.0, self._heartbeat)),
            ("telemetry", self._every(0.2, self._position)),
            ("status", self._every(1.0, self._status)),
            ("physics", self._physics()),
        ):
            self._tasks.append(loop.create_task(coro, name=f"fake vehicle {self.sysid} {name}"))
        return self

    async def __aexit__(self, *exc: object) -> None:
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

    def _boot_ms(self) -> int:
        return int((asyncio.get_running_loop().time() - self._t0) * 1000) & 0xFFFFFFFF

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

    def _position(self) -> None:
        lat, lon, alt = self.geodetic()
        self._send(
            self.link.mav.global_position_int_encode(
                self._boot_ms(), e7(lat), e7(lon), int(alt * 1000), int(alt * 1000), 0, 0, 0, 65535
            )
        )

    def _ready(self) -> bool:
        """Past the boot time it needs for a position estimate (``ready_after_s``)."""
        return asyncio.get_running_loop().time() >= self.mission.ready_at_s

    def statustext(self, severity: int, text: str) -> None:
        """A STATUSTEXT to the ground station (at most 50 characters, as MAVLink carries)."""
        self._send(self.link.mav.statustext_encode(severity, text[:50].encode()))

    def _status(self) -> None:
        f = self.flight
        total = len(f.items)
        self._send(self.link.mav.mission_current_encode(f.current_seq, total, int(f.state), 0))
        remaining = max(0, 100 - int(100 * f.flight_time_s / self.config.endurance_s))
        sensors = 0x20 | 0x8 | 0x1
        self._send(
            self.link.mav.sys_status_encode(
                sensors, sensors, sensors, 200, 12600 - remaining * 10, -1, remaining, 0, 0, 0, 0, 0, 0
            )
        )

    def _home_item(self) -> MissionItem:
        return MissionItem(
            MavCmd.NAV_WAYPOINT,
            Frame.GLOBAL,
            lat_e7=e7(self.config.home_lat_deg),
            lon_e7=e7(self.config.home_lon_deg),
        )

    def _home_position(self) -> None:
        la, lo = e7(self.config.home_lat_deg), e7(self.config.home_lon_deg)
        self._send(
            self.link.mav.home_position_encode(la, lo, 0, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
        )

    def _autopilot_version(self) -> None:
        caps = CAP_MISSION_FLOAT | CAP_MISSION_INT | CAP_COMMAND_INT | CAP_MAVLINK2
        self._send(
            self.link.mav.autopilot_version_encode(
                caps, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid, [0] * 18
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
            dt = (now - last) * self.config.speedup
            # a starved event loop must not let a vehicle fly through a whole hover in one step unseen
            n = max(1, math.ceil(dt / MAX_SIM_STEP_S))
            for i in range(1, n + 1):
                self.flight.step(dt / n)
                self.t_sim_s = (last + (now - last) * i / n - self._epoch) * self.config.speedup
                self._notify()
            last = now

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
        if getattr(msg, "target_system", 0) not in (0, self.sysid):
            return
        if getattr(msg, "target_component", 0) not in (0, 1):
            return
        t = msg.get_type()
        if t.startswith("MISSION_") and self.mission.handle(msg):
            return
        if t == "MISSION_SET_CURRENT":
            self.flight.current_seq = int(msg.seq)
            self._status()
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg)
        elif t == "SET_MODE":
            self._set_mode_custom(int(msg.custom_mode))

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
            {148: self._autopilot_version, 242: self._home_position, 0: self._heartbeat}.get(
                wanted, lambda: None
            )()
            return
        elif cmd in (511, 519, 410):  # SET_MESSAGE_INTERVAL, REQUEST_PROTOCOL_VERSION, GET_HOME_POSITION
            if cmd == 410:
                self._home_position()
        else:
            result = MavResult.UNSUPPORTED
        self._command_ack(msg, result)
        if f.state is MissionState.COMPLETE and f.landed:
            f.armed = False
