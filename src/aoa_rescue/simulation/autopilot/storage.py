"""What the fake vehicle keeps of an uploaded mission item: each autopilot's own conversion, modelled.

A vehicle does not store MAVLink items; it converts each one into its own command record and converts it
back when a ground station downloads the mission. Fields it has no room for come back as 0, numbers come
back in the record's type. The fake stores by these rules; they are judged by the recorded ArduCopter
downloads (``tests/test_recorded.py``), not by the ground's verify, which has rules of its own
(``plan.missions.verify``).

ArduPilot (``libraries/AP_Mission/AP_Mission.cpp``, master of 2025-07: ``mavlink_int_to_mission_cmd``
stores, ``mission_cmd_to_mavlink_int`` sets params 1–4 to 0 and then fills what was stored), for Copter:

- ``NAV_WAYPOINT``: ``cmd.p1 = param1`` (a ``uint16_t``: the hold in whole seconds, truncated); params
  2–4 are not stored (the acceptance radius is ``WPNAV_RADIUS``, yaw follows ``WP_YAW_BEHAVIOR``).
- ``NAV_TAKEOFF``: ``cmd.p1 = param1`` (``uint16_t``); params 2–4 not stored.
- ``DO_CHANGE_SPEED``: ``speed_type = param1`` (``uint8_t``), ``target_ms = param2`` and
  ``throttle_pct = param3`` (floats); param4 not stored.
- ``NAV_RETURN_TO_LAUNCH``: nothing.
- Positions: latitude and longitude as the ``int32`` 1e-7° sent; altitude as ``int32`` centimetres
  (``z * 100.0f`` in float32, truncated), given back as ``float32(alt_cm) * 0.01f`` (30.1 m → 30.099998,
  as recorded). Frames come back as the float variants; commands without a position come back with
  frame 0. Seq 0 is the home position the vehicle holds, not what was sent.

PX4 (``src/modules/mavlink/mavlink_mission.cpp``: ``parse_mavlink_mission_item`` /
``format_mavlink_mission_item``):

- ``NAV_WAYPOINT``: param1 ``time_inside``, param2 ``acceptance_radius``, param4 yaw (kept in radians,
  wrapped to [0, 2π), returned in degrees); param3 not stored.
- ``NAV_TAKEOFF``: param1 ``pitch_min``, param4 yaw as above.
- ``DO_*`` commands: params 1–4 kept as sent. ``NAV_RETURN_TO_LAUNCH``: nothing.
- Positions as sent (double latitude/longitude, float altitude), frames as sent (``_INT`` on an
  integer upload). No home item.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from aoa_rescue.plan.missions.items import FLOAT_FRAME, MavCmd, MissionItem
from aoa_rescue.plan.scenario import Autopilot

__all__ = ["kept_item"]

_NAN = math.nan


def _f32(x: float) -> float:
    return float(np.float32(x))


def _trunc(x: float, lo: int, hi: int) -> float:
    """A float param cast to a C integer type (truncated toward zero, clamped to the type's range)."""
    if math.isnan(x):
        return 0.0
    return float(min(max(math.trunc(_f32(x)), lo), hi))


def _ardupilot(it: MissionItem) -> MissionItem:
    cmd = int(it.command)
    p = [0.0, 0.0, 0.0, 0.0]
    if cmd in (MavCmd.NAV_WAYPOINT, MavCmd.NAV_TAKEOFF):
        p[0] = _trunc(it.param1, 0, 65535)
    elif cmd == MavCmd.DO_CHANGE_SPEED:
        p[:3] = [_trunc(it.param1, 0, 255), _f32(it.param2), _f32(it.param3)]
    elif cmd != MavCmd.NAV_RETURN_TO_LAUNCH:
        return it  # no rule: compared as sent
    if not it.has_position:
        return replace(
            it, frame=0, param1=p[0], param2=p[1], param3=p[2], param4=p[3], lat_e7=0, lon_e7=0, alt_m=0.0
        )
    alt_cm = math.trunc(float(np.float32(it.alt_m) * np.float32(100.0)))
    return replace(
        it,
        frame=FLOAT_FRAME.get(int(it.frame), int(it.frame)),
        param1=p[0],
        param2=p[1],
        param3=p[2],
        param4=p[3],
        alt_m=float(np.float32(alt_cm) * np.float32(0.01)),
    )


def _yaw_deg(p4: float) -> float:
    if math.isnan(p4):
        return _NAN
    return _f32(math.degrees(math.radians(p4) % (2 * math.pi)))


def _px4(it: MissionItem) -> MissionItem:
    cmd = int(it.command)
    if cmd == MavCmd.NAV_WAYPOINT:
        return replace(
            it, param1=_f32(it.param1), param2=_f32(it.param2), param3=0.0, param4=_yaw_deg(it.param4)
        )
    if cmd == MavCmd.NAV_TAKEOFF:
        return replace(it, param1=_f32(it.param1), param2=0.0, param3=0.0, param4=_yaw_deg(it.param4))
    if cmd == MavCmd.NAV_RETURN_TO_LAUNCH:
        return replace(it, param1=0.0, param2=0.0, param3=0.0, param4=0.0)
    return it


def kept_item(item: MissionItem, autopilot: Autopilot) -> MissionItem:
    """``item`` as ``autopilot`` gives it back on download (module docstring): what the fake stores."""
    return _ardupilot(item) if autopilot is Autopilot.ARDUPILOT else _px4(item)
