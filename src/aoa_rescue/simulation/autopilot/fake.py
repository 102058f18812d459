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
badly signed messages. Position listeners (the ToA sensor) get every physics step. What it sends is
``telemetry``'s, how it answers commands ``commands``', the mission protocol ``mission_server``'s; this
class holds the vehicle together: its link, its physics steps and its lifetime.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable
from typing import Any

from aoa_rescue.link.transport import MavEndpoint, Message
from aoa_rescue.plan.missions.items import Frame, MavCmd, MissionItem, e7
from aoa_rescue.plan.scenario import Autopilot
from aoa_rescue.simulation.autopilot.commands import MAV_SEVERITY_CRITICAL, Commands
from aoa_rescue.simulation.autopilot.config import FakeVehicleConfig, Position, SimClock
from aoa_rescue.simulation.autopilot.flight import Flight, FlightMode, MissionState
from aoa_rescue.simulation.autopilot.mission_server import MissionServer
from aoa_rescue.simulation.autopilot.storage import kept_item
from aoa_rescue.simulation.autopilot.telemetry import FLEET_POSITION_GRID_S, BootClock, Telemetry

__all__ = ["FakeVehicle", "FakeVehicleConfig", "Position", "SimClock"]

log = logging.getLogger(__name__)

MAX_SIM_STEP_S = 0.25  # simulated seconds per physics sub-step, however late the loop wakes
DISARM_DELAY_S = 10.0  # ArduCopter's DISARM_DELAY: armed on the ground without taking off
PHYSICS_PERIOD_S = 0.02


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
        self._epoch = 0.0
        self.clock = BootClock(config)
        self.telemetry = Telemetry(config, self.flight, self.link.mav, self._send, self.clock, self._ready)
        self.commands = Commands(self.flight, self.telemetry, self._send, self.statustext)
        self._idle_armed_s = 0.0

    @property
    def intervals(self) -> dict[int, float]:
        """The streams the ground asked for: message id → period (s)."""
        return self.telemetry.intervals

    @property
    def on_grid(self) -> bool:
        """A fleet's running clock: positions go out on its grid only."""
        return self.telemetry.on_grid

    @on_grid.setter
    def on_grid(self, value: bool) -> None:
        self.telemetry.on_grid = value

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
        self.clock.boot(loop.time())
        self._epoch = self.config.epoch_s if self.config.epoch_s is not None else self.clock.t0
        ready = self.config.ready_after_s
        self.mission.ready_at_s = self.clock.t0 + (
            ready if ready is not None else 2.4 if self.ardupilot else 0.0
        )
        self.link.add_handler(self._on_message)
        parts: list[tuple[str, Any]] = [
            ("heartbeat", self._every(1.0, self.telemetry.heartbeat)),
            ("telemetry", self._every(0.02, self.telemetry.streams)),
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

    def geodetic(self) -> tuple[float, float, float]:
        """Current latitude, longitude (deg) and altitude above home (m)."""
        return self.telemetry.geodetic()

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
            k = math.floor((t - self.clock.boot_sim_s) / g + 1e-9) + 1
            while (tg := self.clock.boot_sim_s + k * g) <= t_end_s + 1e-9:
                self._step_to(tg - t, tg)
                t = tg
                self.telemetry.grid_sample(k)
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
            self.telemetry.vel_enu = (float(d[0]), float(d[1]), float(d[2]))
            self.t_sim_s = t_end_s - dt_s * (n - i) / n
            self._notify()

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
            self.telemetry.mission_current()
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self.commands.command(msg)
        elif t == "SET_MODE":
            self.commands.set_mode_custom(int(msg.custom_mode))
        elif t == "REQUEST_DATA_STREAM":
            self.telemetry.request_data_stream(msg)
