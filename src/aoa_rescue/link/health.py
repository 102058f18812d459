"""Is a vehicle ready to arm and fly a mission, and if not, what is missing; and which telemetry to ask for.

The first GLOBAL_POSITION_INT is not readiness: ArduCopter sends it at 0,0 before its EKF has a position.
Readiness is the conjunction of what the autopilot itself reports:

- ``EKF_STATUS_REPORT.flags``: attitude, horizontal velocity and absolute horizontal and vertical
  position (``EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_POS_HORIZ_ABS | EKF_POS_VERT_ABS``), and not
  ``EKF_CONST_POS_MODE`` (the EKF is dead-reckoning on a constant position);
- ``GPS_RAW_INT.fix_type`` ≥ 3 (3D fix);
- ``SYS_STATUS``: the pre-arm check bit (``MAV_SYS_STATUS_PREARM_CHECK``) healthy when it is present;
- a ``GLOBAL_POSITION_INT`` away from 0,0.

PX4 sends no EKF_STATUS_REPORT; a vehicle that never sends one is judged on the rest. The reason the
autopilot gives for failing its pre-arm checks comes only as STATUSTEXT (ArduPilot: ``PreArm: Battery 1
below minimum arming voltage``, ``Arm: Need Position Estimate``; PX4: ``Preflight Fail: …``): the newest
one is kept and said with the failing check, so a refusal names the autopilot's own reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from aoa_rescue.link.transport import Message

__all__ = ["STREAMS", "TELEMETRY", "Readiness"]

EKF_ATTITUDE, EKF_VELOCITY_HORIZ, EKF_POS_HORIZ_ABS, EKF_POS_VERT_ABS = 1, 2, 16, 32
EKF_CONST_POS_MODE = 128
EKF_NEEDED = EKF_ATTITUDE | EKF_VELOCITY_HORIZ | EKF_POS_HORIZ_ABS | EKF_POS_VERT_ABS
PREARM_CHECK = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK
_PREARM_PREFIXES = ("PreArm:", "Arm:", "Preflight Fail", "Preflight fail")  # ArduPilot, PX4

# What the ground station needs from every vehicle, with the period it asks for (MAV_CMD_SET_MESSAGE_INTERVAL).
TELEMETRY: dict[str, tuple[int, float]] = {
    "SYS_STATUS": (1, 1.0),
    "GPS_RAW_INT": (24, 1.0),
    "SYSTEM_TIME": (2, 1.0),  # GNSS time: the operation's clock (``gnsstime``)
    "GLOBAL_POSITION_INT": (33, 0.2),
    "MISSION_CURRENT": (42, 1.0),
    "EKF_STATUS_REPORT": (193, 1.0),
    "EXTENDED_SYS_STATE": (245, 1.0),
}
# The same, for firmware that only knows REQUEST_DATA_STREAM: MAV_DATA_STREAM id → rate (Hz).
STREAMS = {2: 1, 6: 5, 12: 1}  # EXTENDED_STATUS, POSITION, EXTRA3


@dataclass
class Readiness:
    """What a vehicle last said about its position estimate, fix and pre-arm checks (module docstring)."""

    position: tuple[int, int] | None = None
    fix_type: int | None = None
    ekf_flags: int | None = None
    prearm_ok: bool | None = None
    prearm_reasons: dict[str, float] = field(default_factory=dict)  # pre-arm STATUSTEXT → when received

    def update(self, msg: Message) -> None:
        """Take one message from the vehicle (any type; the others are ignored)."""
        t = msg.get_type()
        if t == "GLOBAL_POSITION_INT":
            self.position = (int(msg.lat), int(msg.lon))
        elif t == "GPS_RAW_INT":
            self.fix_type = int(msg.fix_type)
        elif t == "EKF_STATUS_REPORT":
            self.ekf_flags = int(msg.flags)
        elif t == "SYS_STATUS" and int(msg.onboard_control_sensors_present) & PREARM_CHECK:
            self.prearm_ok = bool(int(msg.onboard_control_sensors_health) & PREARM_CHECK)
        elif t == "STATUSTEXT":
            text = str(msg.text).strip()
            if text.startswith(_PREARM_PREFIXES):
                self.prearm_reasons.pop(text[:120], None)
                self.prearm_reasons[text[:120]] = float(getattr(msg, "_timestamp", 0.0) or 0.0)
                while len(self.prearm_reasons) > 8:
                    self.prearm_reasons.pop(next(iter(self.prearm_reasons)))

    def prearm_reason(self) -> str | None:
        """The autopilot's newest refusal: the pre-arm STATUSTEXTs that came with the newest one (an
        ArduPilot refusal sends several at once, recorded: ``Arm: Accels inconsistent``, ``Arm: AHRS:
        waiting for home``), in order; None before any."""
        if not self.prearm_reasons:
            return None
        newest = max(self.prearm_reasons.values())
        return "; ".join(k for k, at in self.prearm_reasons.items() if at >= newest - 1.0)

    def missing(self) -> list[str]:
        """What stands between the vehicle and arming, in words; empty when ready."""
        out: list[str] = []
        if self.position is None:
            out.append("no position received")
        elif self.position == (0, 0):
            out.append("position 0,0 (no estimate yet)")
        if self.fix_type is None:
            out.append("no GPS_RAW_INT received")
        elif self.fix_type < 3:
            out.append(f"GPS fix type {self.fix_type} (needs 3D)")
        if self.ekf_flags is not None:
            lacking = EKF_NEEDED & ~self.ekf_flags
            if lacking or self.ekf_flags & EKF_CONST_POS_MODE:
                out.append(f"EKF not using an absolute position (flags 0x{self.ekf_flags:x})")
        if self.prearm_ok is False:
            why = f" ({reason})" if (reason := self.prearm_reason()) else ""
            out.append(f"pre-arm checks failing{why}")
        return out

    @property
    def ready(self) -> bool:
        """Nothing missing."""
        return not self.missing()
