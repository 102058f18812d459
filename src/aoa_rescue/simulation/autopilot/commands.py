"""How a fake vehicle answers commands (COMMAND_LONG, COMMAND_INT) and SET_MODE, as ArduCopter and PX4
do: arming refused without a position estimate (the reason as STATUSTEXT, the ACK only FAILED), the
modes that need a position likewise, MISSION_START, take-off, RTL, land, hold, the mission's current item,
message intervals and requested messages; every command acknowledged with its result."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from aoa_rescue.link.errors import MavResult
from aoa_rescue.link.transport import Message
from aoa_rescue.plan.missions.items import MavCmd
from aoa_rescue.simulation.autopilot.flight import Flight, FlightMode, MissionState
from aoa_rescue.simulation.autopilot.telemetry import AP_MODES, PX4_MODES, Telemetry

__all__ = ["MAV_SEVERITY_CRITICAL", "Commands"]

MAV_SEVERITY_CRITICAL = 2
NEEDS_POSITION = {FlightMode.AUTO, FlightMode.GUIDED, FlightMode.LOITER, FlightMode.RTL}
FORCE_DISARM = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: disarm even in the air


class Commands:
    """The command side of one fake vehicle (module docstring). ``send(msg, to_sysid)`` puts a message on
    its link; ``statustext(severity, text)`` says something to the ground station."""

    def __init__(
        self,
        flight: Flight,
        telemetry: Telemetry,
        send: Callable[[Message, int | None], None],
        statustext: Callable[[int, str], None],
    ) -> None:
        self.flight, self.telemetry, self.send, self.statustext = flight, telemetry, send, statustext
        self.ardupilot = telemetry.ardupilot

    def ack(self, msg: Message, result: int) -> None:
        """COMMAND_ACK to the command's sender."""
        mav: Any = self.telemetry.mav
        self.send(
            mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()),
            msg.get_srcSystem(),
        )

    def mode_of(self, custom: int, sub: int | None = None) -> FlightMode | None:
        """The flight mode a custom mode (PX4: with its sub mode) names, or None."""
        if self.ardupilot:
            return next((m for m, c in AP_MODES.items() if c == custom), None)
        main, sub_mode = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
        if sub is not None:
            main, sub_mode = custom, sub
        return next((m for m, (a, b) in PX4_MODES.items() if (a, b) == (main, sub_mode)), None)

    def set_mode_custom(self, custom: int, sub: int | None = None) -> int:
        """Change mode (SET_MODE, MAV_CMD_DO_SET_MODE); the result an ACK carries."""
        mode = self.mode_of(custom, sub)
        if mode is None:
            return MavResult.UNSUPPORTED
        if mode in NEEDS_POSITION and not self.telemetry.ready() and self.ardupilot:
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

    def command(self, msg: Message) -> None:
        """One COMMAND_LONG or COMMAND_INT: done and acknowledged (UNSUPPORTED for one it does not know)."""
        cmd = int(msg.command)
        p: list[Any] = [msg.param1, msg.param2, msg.param3, msg.param4]
        f = self.flight
        if cmd in (512, 520):  # MAV_CMD_REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES: ACK first
            self.ack(msg, MavResult.ACCEPTED)
            self.telemetry.requested(int(p[0]) if cmd == 512 else 148)()
            return
        if cmd == 224 and 0 <= int(p[0]) < len(f.items):  # DO_SET_MISSION_CURRENT: ACK, MISSION_CURRENT
            self.ack(msg, MavResult.ACCEPTED)
            f.set_current(int(p[0]))
            self.telemetry.mission_current()
            return
        self.ack(msg, self._result(cmd, p, msg))
        if f.state is MissionState.COMPLETE and f.landed:
            f.armed = False

    def _result(self, cmd: int, p: list[Any], msg: Message) -> int:
        """Do one command that is acknowledged after it is done; its result."""
        f = self.flight
        if cmd == 400:  # MAV_CMD_COMPONENT_ARM_DISARM
            return self._arm(p[0] >= 0.5, p[1] == FORCE_DISARM)
        if cmd == 176:  # MAV_CMD_DO_SET_MODE
            return self.set_mode_custom(int(p[1]), None if self.ardupilot else int(p[2]))
        if cmd == 300:  # MAV_CMD_MISSION_START
            if not f.items:
                return MavResult.DENIED
            if not f.armed:
                return MavResult.FAILED
            f.start_mission(int(p[0]) if p[0] else None)
            return MavResult.ACCEPTED
        if cmd == int(MavCmd.NAV_TAKEOFF):
            alt = float(msg.param7 if msg.get_type() == "COMMAND_LONG" else msg.z)
            if not (f.armed and alt > 0):
                return MavResult.DENIED
            f.takeoff(alt)
            return MavResult.ACCEPTED
        modes = {int(MavCmd.NAV_RETURN_TO_LAUNCH): FlightMode.RTL, int(MavCmd.NAV_LAND): FlightMode.LAND}
        if cmd in modes or cmd == 252:  # MAV_CMD_OVERRIDE_GOTO: param1 0 = hold
            f.mode = modes.get(cmd, FlightMode.LOITER)
            return MavResult.ACCEPTED
        if cmd == 224:  # DO_SET_MISSION_CURRENT to an item the mission does not have
            return MavResult.DENIED
        if cmd == 511:  # MAV_CMD_SET_MESSAGE_INTERVAL
            return self.telemetry.set_interval(int(p[0]), float(p[1]))
        if cmd in (519, 410):  # REQUEST_PROTOCOL_VERSION, GET_HOME_POSITION
            if cmd == 410:
                self.telemetry.home_position()
            return MavResult.ACCEPTED
        return MavResult.UNSUPPORTED

    def _arm(self, arm: bool, force: bool) -> int:
        """Arm (refused without a position estimate, the reason as STATUSTEXT) or disarm (on the ground,
        or forced)."""
        f = self.flight
        if arm and not f.armed and not force and not self.telemetry.ready():
            self.statustext(MAV_SEVERITY_CRITICAL, "PreArm: Need Position Estimate")
            return MavResult.FAILED
        if arm:
            f.armed = True
        elif f.landed or force:
            f.armed = False
        else:
            return MavResult.DENIED
        return MavResult.ACCEPTED
