"""Mission files: QGroundControl ``.plan`` (JSON) and ``QGC WPL 110`` ``.waypoints``, written and read back.

``.plan`` follows the QGC file-format docs: ``fileType`` Plan, version 1; ``mission`` version 2 with
``firmwareType`` (3 ArduPilot, 12 PX4), ``vehicleType`` 2 (quadrotor), ``plannedHomePosition`` and the items
*without* home; NaN params are written as JSON ``null``; a circular inclusion ``geoFence`` around the CR.
QGroundControl opens it; MAVSDK's ``MissionRaw.import_qgroundcontrol_mission`` reads it too.

``.waypoints`` is the plain-text format Mission Planner, QGroundControl and MAVProxy (``wp load``) open:
tab-separated, line 0 is home, coordinates written from the integer degrees × 1e7 with all 7 decimals
(``%f`` would keep only 6, i.e. 11 cm), params with ``repr`` so that floats round-trip exactly.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from decimal import ROUND_HALF_EVEN, Decimal, InvalidOperation
from pathlib import Path
from typing import Any

from aoa_rescue.errors import AoaRescueError
from aoa_rescue.plan.missions.items import MAV_AUTOPILOT, Mission, MissionItem, e7
from aoa_rescue.plan.scenario import Autopilot

__all__ = [
    "MissionFile",
    "MissionFileError",
    "plan_json",
    "read_plan",
    "read_waypoints",
    "waypoints_text",
    "write_plan",
    "write_waypoints",
]

VEHICLE_TYPE_QUADROTOR = 2


class MissionFileError(AoaRescueError):
    """A mission file that cannot be read: names the file and what is wrong."""


@dataclass(frozen=True)
class MissionFile:
    """What a mission file holds: home and the items after it (take-off first)."""

    home_lat_e7: int
    home_lon_e7: int
    items: tuple[MissionItem, ...]
    autopilot: Autopilot | None = None


def _param(x: float) -> float | None:
    return None if math.isnan(x) else x


def _item_json(item: MissionItem, jump_id: int) -> dict[str, Any]:
    d: dict[str, Any] = {
        "type": "SimpleItem",
        "autoContinue": bool(item.autocontinue),
        "command": int(item.command),
        "doJumpId": jump_id,
        "frame": int(item.frame),
        "params": [
            _param(item.param1),
            _param(item.param2),
            _param(item.param3),
            _param(item.param4),
            item.lat_deg if item.has_position else 0,
            item.lon_deg if item.has_position else 0,
            item.alt_m,
        ],
    }
    if item.has_position:
        d |= {"AMSLAltAboveTerrain": None, "Altitude": item.alt_m, "AltitudeMode": 1}
    return d


def plan_json(
    mission: Mission, geofence_radius_m: float, center_lat_deg: float, center_lon_deg: float, speed_m_s: float
) -> dict[str, Any]:
    """The ``.plan`` document of one mission, with a circular inclusion fence around the CR."""
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "aoa-rescue",
        "mission": {
            "version": 2,
            "firmwareType": MAV_AUTOPILOT[mission.autopilot],
            "vehicleType": VEHICLE_TYPE_QUADROTOR,
            "cruiseSpeed": speed_m_s,
            "hoverSpeed": speed_m_s,
            "globalPlanAltitudeMode": 1,
            "plannedHomePosition": [mission.home_lat_e7 / 1e7, mission.home_lon_e7 / 1e7, 0],
            "items": [_item_json(it, i + 1) for i, it in enumerate(mission.items)],
        },
        "geoFence": {
            "version": 2,
            "circles": [
                {
                    "version": 1,
                    "inclusion": True,
                    "circle": {"center": [center_lat_deg, center_lon_deg], "radius": geofence_radius_m},
                }
            ],
            "polygons": [],
        },
        "rallyPoints": {"version": 2, "points": []},
    }


def write_plan(path: Path, document: dict[str, Any]) -> None:
    """Write a ``.plan`` document (``allow_nan=False``: a NaN must already be ``null``)."""
    path.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n", encoding="utf-8")


def _nan(x: Any) -> float:
    return math.nan if x is None else float(x)


def read_plan(path: Path) -> MissionFile:
    """Read a ``.plan`` file's mission (simple items only), raising :class:`MissionFileError` if malformed."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        if doc.get("fileType") != "Plan":
            raise ValueError(f"fileType is {doc.get('fileType')!r}, not 'Plan'")
        m = doc["mission"]
        home = m["plannedHomePosition"]
        items = []
        for i, raw in enumerate(m["items"]):
            if raw.get("type") != "SimpleItem":
                raise ValueError(f"item {i + 1} is a {raw.get('type')!r}, only SimpleItem is supported")
            p = raw["params"]
            items.append(
                MissionItem(
                    int(raw["command"]),
                    int(raw["frame"]),
                    _nan(p[0]),
                    _nan(p[1]),
                    _nan(p[2]),
                    _nan(p[3]),
                    e7(_nan(p[4])),
                    e7(_nan(p[5])),
                    _nan(p[6]),
                    bool(raw["autoContinue"]),
                )
            )
        fw = {3: Autopilot.ARDUPILOT, 12: Autopilot.PX4}.get(int(m.get("firmwareType", 0)))
        return MissionFile(e7(float(home[0])), e7(float(home[1])), tuple(items), fw)
    except (OSError, ValueError, KeyError, IndexError, TypeError) as exc:
        raise MissionFileError(f"{path}: not a readable QGC plan: {exc}") from None


def _deg7(value_e7: int) -> str:
    sign = "-" if value_e7 < 0 else ""
    whole, frac = divmod(abs(value_e7), 10_000_000)
    return f"{sign}{whole}.{frac:07d}"


def _num(x: float) -> str:
    x = float(x)
    return repr(int(x)) if x.is_integer() else repr(x)


def _wpl_line(seq: int, current: bool, item: MissionItem) -> str:
    return "\t".join(
        [
            str(seq),
            "1" if current else "0",
            str(int(item.frame)),
            str(int(item.command)),
            _num(item.param1),
            _num(item.param2),
            _num(item.param3),
            _num(item.param4),
            _deg7(item.lat_e7),
            _deg7(item.lon_e7),
            _num(item.alt_m),
            "1" if item.autocontinue else "0",
        ]
    )


def waypoints_text(mission: Mission) -> str:
    """The ``QGC WPL 110`` text: home as line 0 (current), then the items in their file frames."""
    lines = ["QGC WPL 110", _wpl_line(0, True, mission.home_item())]
    lines += [_wpl_line(i + 1, False, it) for i, it in enumerate(mission.items)]
    return "\n".join(lines) + "\n"


def write_waypoints(path: Path, mission: Mission) -> None:
    """Write the ``.waypoints`` file of one mission."""
    path.write_text(waypoints_text(mission), encoding="utf-8")


def _deg_to_e7(text: str) -> int:
    """Decimal degrees → integer degrees × 1e7, exactly (Decimal, no binary-float detour)."""
    return int((Decimal(text.strip()) * 10_000_000).to_integral_value(ROUND_HALF_EVEN))


def read_waypoints(path: Path) -> MissionFile:
    """Read a ``QGC WPL 110`` file; line 0 is home. Raises :class:`MissionFileError` if malformed."""
    try:
        lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
        if not lines or not lines[0].startswith("QGC WPL 110"):
            raise ValueError("first line is not 'QGC WPL 110'")
        rows = [ln.split("\t") for ln in lines[1:]]
        for n, row in enumerate(rows, start=2):
            if len(row) != 12:
                raise ValueError(f"line {n} has {len(row)} tab-separated fields, not 12")
        items = [
            MissionItem(
                int(r[3]),
                int(r[2]),
                float(r[4]),
                float(r[5]),
                float(r[6]),
                float(r[7]),
                _deg_to_e7(r[8]),
                _deg_to_e7(r[9]),
                float(r[10]),
                r[11].strip() == "1",
            )
            for r in rows
        ]
        if not items:
            raise ValueError("no home line")
        home = items[0]
        return MissionFile(home.lat_e7, home.lon_e7, tuple(items[1:]))
    except (OSError, ValueError, InvalidOperation) as exc:
        raise MissionFileError(f"{path}: not a readable QGC WPL 110 file: {exc}") from None
