"""The verify's rule: does a downloaded mission item fly as the one uploaded? Field by field.

A verify exists to prove that the vehicle will fly the plan, not that it runs one firmware version. So a
field passes when it comes back as sent (an exact echo always passes) or in a form some autopilot is known
to store it in, and fails on anything the vehicle would fly differently:

- command: as sent. Position (waypoint, take-off, land): latitude and longitude to the 1e-7° sent; the
  altitude within a centimetre (ArduPilot keeps ``int32`` centimetres and gives back
  ``float32(alt_cm) * 0.01f``: 30.1 m → 30.099998); the frame as sent or its non-``_INT`` variant
  (ArduPilot gives back frame 3 for 6, recorded). Commands without a position: frame, x, y, z not flown.
- NAV_WAYPOINT: the hold (param1) as sent or in whole seconds, truncated (ArduPilot's ``uint16_t``:
  24.28 s → 24 s, recorded); acceptance and pass radius (params 2, 3) as sent or 0 (dropped: the
  vehicle's default radius, as ArduPilot does); yaw (param4) as sent, 0 (dropped: ArduPilot, which yaws by
  ``WP_YAW_BEHAVIOR``; NaN comes back as 0, recorded) or wrapped to [0°, 360°) (PX4).
- NAV_TAKEOFF, NAV_LAND: params 1–3 as sent or 0 (ArduPilot keeps the take-off's param1 in whole
  seconds), yaw as for a waypoint.
- DO_CHANGE_SPEED: speed type as sent (or its ``uint8_t``), speed as sent, throttle as sent (or the
  ``int8_t`` of older ArduPilot), param4 as sent or 0. NAV_RETURN_TO_LAUNCH: no parameter is flown.
- Any other command: every parameter as sent.

Numbers travel as float32, so each is compared after a float32 round trip. Where the rules were read:
:data:`RULES_READ_FROM`.
"""

from __future__ import annotations

import math

import numpy as np

from aoa_rescue.plan.missions.items import FLOAT_FRAME, MavCmd, MissionItem
from aoa_rescue.plan.scenario import Autopilot

__all__ = ["ALT_TOLERANCE_M", "RULES_READ_FROM", "download_difference", "stored_hold_s", "unchecked_firmware"]

ALT_TOLERANCE_M = 0.01  # ArduPilot keeps centimetres

# Where each autopilot's storage rules were read and checked: (major, minor) versions, and the sources.
RULES_READ_FROM: dict[Autopilot, tuple[tuple[tuple[int, int], ...], str]] = {
    Autopilot.ARDUPILOT: (
        ((4, 5), (4, 6), (4, 7)),
        "AP_Mission.cpp and MissionItemProtocol.cpp (ArduPilot master, 2025-07; 4.5 and 4.6 store alike),"
        " checked against ArduCopter V4.7.0-dev SITL downloads (2598e9d4)",
    ),
    Autopilot.PX4: (
        ((1, 14), (1, 15)),
        "mavlink_mission.cpp (PX4 v1.14, v1.15): parse_mavlink_mission_item / format_mavlink_mission_item",
    ),
}


def _f32(x: float) -> float:
    return float(np.float32(x))


def _same(a: float, b: float) -> bool:
    fa, fb = _f32(a), _f32(b)
    return (math.isnan(fa) and math.isnan(fb)) or fa == fb


def _int_of(x: float, lo: int, hi: int) -> float:
    """A float param cast to a C integer type (truncated toward zero, clamped to the type's range)."""
    return 0.0 if math.isnan(x) else float(min(max(math.trunc(_f32(x)), lo), hi))


def stored_hold_s(hold_s: float, autopilot: Autopilot) -> float:
    """The hold the vehicle will fly for a waypoint's param1 (ArduPilot: whole seconds, truncated)."""
    return _int_of(hold_s, 0, 65535) if autopilot is Autopilot.ARDUPILOT else _f32(hold_s)


def _yaw_forms(x: float) -> list[float]:
    return [x, 0.0] if math.isnan(x) else [x, 0.0, x % 360.0]


def _param_forms(cmd: int, index: int, x: float) -> list[float] | None:
    """The forms in which param ``index`` (0–3) of command ``cmd``, sent as ``x``, may come back; None
    when the command does not fly it."""
    if cmd == MavCmd.NAV_RETURN_TO_LAUNCH:
        return None
    if cmd == MavCmd.NAV_WAYPOINT:
        return [[x, _int_of(x, 0, 65535)], [x, 0.0], [x, 0.0], _yaw_forms(x)][index]
    if cmd in (MavCmd.NAV_TAKEOFF, MavCmd.NAV_LAND):
        return [[x, _int_of(x, 0, 65535), 0.0], [x, 0.0], [x, 0.0], _yaw_forms(x)][index]
    if cmd == MavCmd.DO_CHANGE_SPEED:
        return [[x, _int_of(x, 0, 255)], [x], [x, _int_of(x, -128, 127)], [x, 0.0]][index]
    return [x]


def download_difference(sent: MissionItem, got: MissionItem) -> str | None:
    """None if ``got`` flies as ``sent`` (the module docstring's rules); else what differs, in words."""
    if int(sent.command) != int(got.command):
        return f"command {got.command} ≠ {sent.command}"
    if sent.has_position:
        if FLOAT_FRAME.get(sent.frame, sent.frame) != FLOAT_FRAME.get(got.frame, got.frame):
            return f"frame {got.frame} ≠ {sent.frame}"
        if (sent.lat_e7, sent.lon_e7) != (got.lat_e7, got.lon_e7):
            return f"position {got.lat_e7, got.lon_e7} ≠ {sent.lat_e7, sent.lon_e7}"
        if not abs(_f32(got.alt_m) - _f32(sent.alt_m)) <= ALT_TOLERANCE_M + 1e-5:
            return f"alt_m {got.alt_m!r} ≠ {sent.alt_m!r} (beyond a centimetre)"
    names = ("param1", "param2", "param3", "param4")
    for index, name in enumerate(names):
        x, y = getattr(sent, name), getattr(got, name)
        forms = _param_forms(int(sent.command), index, x)
        if forms is not None and not any(_same(y, f) for f in forms):
            return f"{name} {y!r} ≠ {x!r}"
    return None


def unchecked_firmware(autopilot: Autopilot, flight_sw_version: int) -> str | None:
    """A warning when the vehicle's firmware (AUTOPILOT_VERSION ``flight_sw_version``: major, minor, patch
    in its three high bytes) is not one the storage rules were checked against; None when it is."""
    major, minor = (flight_sw_version >> 24) & 0xFF, (flight_sw_version >> 16) & 0xFF
    checked, source = RULES_READ_FROM[autopilot]
    if (major, minor) in checked:
        return None
    known = ", ".join(f"{a}.{b}" for a, b in checked)
    return (
        f"{autopilot.value} {major}.{minor}: the verify's storage rules were checked against {known} only "
        f"({source}); a refused verify may be a rule, not the vehicle"
    )
