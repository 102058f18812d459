"""MAVLink mission items as typed values, and each autopilot dialect's numbering.

Coordinates are kept as the integers the wire carries (degrees × 1e7, ``MISSION_ITEM_INT``), so every
conversion to a file and back is lossless. Altitudes are metres relative to take-off.
"""

from __future__ import annotations

import enum
import hashlib
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

from aoa_rescue.plan.scenario import Autopilot

__all__ = [
    "FLOAT_FRAME",
    "INT_FRAME",
    "MAV_AUTOPILOT",
    "Frame",
    "MavCmd",
    "Mission",
    "MissionItem",
    "WireItem",
    "e7",
    "from_e7",
    "stops_fingerprint",
]


class MavCmd(enum.IntEnum):
    """The MAV_CMD values our missions use."""

    NAV_WAYPOINT = 16
    NAV_RETURN_TO_LAUNCH = 20
    NAV_LAND = 21
    NAV_TAKEOFF = 22
    DO_CHANGE_SPEED = 178


class Frame(enum.IntEnum):
    """MAV_FRAME values: files use the float frames, the wire the ``_INT`` ones."""

    GLOBAL = 0
    MISSION = 2
    GLOBAL_RELATIVE_ALT = 3
    GLOBAL_INT = 5
    GLOBAL_RELATIVE_ALT_INT = 6


MAV_AUTOPILOT = {Autopilot.ARDUPILOT: 3, Autopilot.PX4: 12}  # MAV_AUTOPILOT_ARDUPILOTMEGA, _PX4

# The float frame of each INT frame: files and ArduPilot's downloads use the former, our uploads the latter.
FLOAT_FRAME = {
    int(Frame.GLOBAL_RELATIVE_ALT_INT): int(Frame.GLOBAL_RELATIVE_ALT),
    int(Frame.GLOBAL_INT): int(Frame.GLOBAL),
}
INT_FRAME = {v: k for k, v in FLOAT_FRAME.items()}


def e7(deg: float) -> int:
    """Degrees → the wire's integer degrees × 1e7 (rounded, never truncated)."""
    return round(deg * 1e7)


def from_e7(value: int) -> float:
    """Integer degrees × 1e7 → degrees."""
    return value / 1e7


def _key(x: float) -> float | None:
    return None if math.isnan(x) else x


@dataclass(frozen=True, eq=False)
class MissionItem:
    """One mission item without its sequence number; NaN params mean "unchanged / default"."""

    command: int
    frame: int
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    lat_e7: int = 0
    lon_e7: int = 0
    alt_m: float = 0.0
    autocontinue: bool = True

    def key(self) -> tuple[object, ...]:
        """A comparable tuple in which NaN equals NaN."""
        return (
            int(self.command),
            int(self.frame),
            _key(self.param1),
            _key(self.param2),
            _key(self.param3),
            _key(self.param4),
            self.lat_e7,
            self.lon_e7,
            _key(float(self.alt_m)),
            bool(self.autocontinue),
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, MissionItem) and self.key() == other.key()

    def __hash__(self) -> int:
        return hash(self.key())

    @property
    def lat_deg(self) -> float:
        """Latitude, degrees."""
        return from_e7(self.lat_e7)

    @property
    def lon_deg(self) -> float:
        """Longitude, degrees."""
        return from_e7(self.lon_e7)

    @property
    def has_position(self) -> bool:
        """True for the commands whose x/y/z are a position."""
        return self.command in (MavCmd.NAV_WAYPOINT, MavCmd.NAV_TAKEOFF, MavCmd.NAV_LAND)


@dataclass(frozen=True)
class WireItem:
    """A mission item as sent: its sequence number and ``current`` flag in the vehicle's dialect."""

    seq: int
    current: bool
    item: MissionItem


@dataclass(frozen=True)
class Mission:
    """One vehicle's mission: home (take-off point) and the items after it, dialect-independent.

    Attributes:
        team, vehicle, sysid, autopilot: whose mission this is.
        home_lat_e7, home_lon_e7: the take-off point.
        items: take-off first, then the rest; home is not among them.
        stop_items: for each measuring stop k, the index into ``items`` of its hover waypoint.
    """

    team: str
    vehicle: str
    sysid: int
    autopilot: Autopilot
    home_lat_e7: int
    home_lon_e7: int
    items: tuple[MissionItem, ...]
    stop_items: tuple[int, ...] = field(default=())

    @property
    def label(self) -> str:
        """``team/vehicle (sysid N)``, used in every message about this mission."""
        return f"{self.team}/{self.vehicle} (sysid {self.sysid})"

    def home_item(self) -> MissionItem:
        """ArduPilot's seq 0: a waypoint at home, absolute frame, altitude 0."""
        return MissionItem(
            MavCmd.NAV_WAYPOINT, Frame.GLOBAL, lat_e7=self.home_lat_e7, lon_e7=self.home_lon_e7
        )

    @property
    def seq_offset(self) -> int:
        """Sequence number of ``items[0]`` on the wire: 1 on ArduPilot (seq 0 is home), 0 on PX4."""
        return 1 if self.autopilot is Autopilot.ARDUPILOT else 0

    def wire_items(self, *, int_frames: bool = True, current_seq: int = 0) -> list[WireItem]:
        """The items with their sequence numbers as this vehicle's dialect numbers them; ``current_seq`` is
        flagged current (PX4 continues from it when the mission is replaced in flight)."""
        body = [_wire_frame(i) if int_frames else i for i in self.items]
        items = ([self.home_item()] if self.autopilot is Autopilot.ARDUPILOT else []) + body
        return [WireItem(seq, seq == current_seq, it) for seq, it in enumerate(items)]

    @property
    def fingerprint(self) -> str:
        """``stops_fingerprint`` of this mission's hover points."""
        return stops_fingerprint([(self.items[i].lat_e7, self.items[i].lon_e7) for i in self.stop_items])

    def stop_seqs(self) -> tuple[int, ...]:
        """Wire sequence number of each stop's hover waypoint (k = 0 … K − 1)."""
        return tuple(i + self.seq_offset for i in self.stop_items)


def _wire_frame(item: MissionItem) -> MissionItem:
    return replace(item, frame=INT_FRAME.get(int(item.frame), int(item.frame)))


def stops_fingerprint(points_e7: Sequence[tuple[int, int]]) -> str:
    """A short name for a mission's hover points, in order: what an onboard agent downloaded and what the
    ground uploaded must agree on it before the drone is armed (``"<n> stops <hex>"``)."""
    text = ";".join(f"{la},{lo}" for la, lo in points_e7)
    return f"{len(points_e7)} stops {hashlib.sha256(text.encode()).hexdigest()[:12]}"
