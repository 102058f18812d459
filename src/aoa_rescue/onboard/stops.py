"""Which of its mission's stops a vehicle hovers at, from its own position samples: the agent measures a
pulse only there. No I/O: the agent's copy of the mission, the autopilot's current item and flight mode
come in; a stop index (or None) goes out, and a wish to download the mission again when the vehicle
hovers at a stop item away from where our copy has it."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.onboard.track import Sample
from aoa_rescue.plan.missions.items import MavCmd, MissionItem

__all__ = ["REFRESH_AFTER_S", "STEADY_M_S", "MissionCopy", "StopFinder"]

STEADY_M_S = 0.3  # a hover is steady below this speed
REFRESH_AFTER_S = 1.0  # a steady hover away from its stored item this long: the mission changed


@dataclass
class MissionCopy:
    """The agent's copy of its mission: the items as downloaded and which wire seqs are stops."""

    stops: dict[int, int]  # wire seq → stop index
    items: list[MissionItem]


class StopFinder:
    """The stop a steady sample hovers at (``stop``), stops in order (``last_stop``: the newest measured).

    ``refresh(seq)`` is called (once per item) when the vehicle hovers steadily at stop item ``seq`` for
    ``REFRESH_AFTER_S`` away from where our copy has it: the ground has replaced the mission in flight (a
    re-plan keeps the item count, so MISSION_CURRENT cannot tell); it returns False when a download is
    already under way (asked again later)."""

    def __init__(self, radius_m: float, refresh: Callable[[int], bool], last_stop: int = -1) -> None:
        self.radius_m = max(radius_m, 0.5)
        self.refresh = refresh
        self.last_stop = last_stop  # stops are measured in order: one passed again later is not measured
        self._elsewhere_since_ms: int | None = None  # since when a steady hover is away from its item
        self._refreshed_at: int | None = None  # the item a re-download was asked for

    def stop(self, where: Sample, m: MissionCopy | None, seq: int | None, mode: str | None) -> int | None:
        """The stop this sample hovers steadily at, or None. Found by position among the mission's stops,
        not from the MISSION_CURRENT that came last (it lags or leads the hover by a message, which would
        make the pulses at a hover's edges depend on when messages happened to arrive); in order, so a stop
        passed over again later (the return to a take-off point that is the first stop) is not measured.
        A stop is begun only in AUTO on its hover item (:meth:`_flying_item_of`): a vehicle braking near
        a stop in RTL, or on its way elsewhere, measures nothing (as recorded on ArduCopter, an explorer
        sent home braked 0.08 m from its next stop)."""
        if m is None or where.speed_m_s > STEADY_M_S:
            return None
        for item, stop in m.stops.items():
            wp = m.items[item]
            e, n, _ = geodetic_to_enu(where.lat_deg, where.lon_deg, 0.0, wp.lat_deg, wp.lon_deg)
            if math.hypot(float(e), float(n)) <= self.radius_m and abs(where.alt_m - wp.alt_m) <= max(
                self.radius_m, 1.0
            ):
                self._elsewhere_since_ms = None
                if stop < self.last_stop:  # flown before: an explorer's return passes over its first stop
                    return None
                if not self._flying_item_of(stop, m, seq, mode):
                    return None
                self.last_stop = stop
                return stop
        if seq is not None and seq in m.stops:
            self._hovering_elsewhere(where, seq)
        return None

    def _flying_item_of(self, stop: int, m: MissionCopy, seq: int | None, mode: str | None) -> bool:
        """May a steady sample at ``stop``'s position be measured? Going on with the stop being measured:
        yes, whatever MISSION_CURRENT and the mode say by now (they move on as the hold ends, a message
        before the vehicle does, and a hover's last pulses must not depend on when a message happened to
        arrive: a simulation repeats exactly). A stop not measured yet: only in AUTO, with the autopilot
        on that stop's hover item or on its way into it (a take-off or DO command before it, no waypoint
        between: an explorer that takes off at its first stop). Unknown (nothing heard yet): yes."""
        if self.last_stop == stop:
            return True
        if mode is not None and mode != "AUTO":
            return False
        if seq is None:
            return True
        items = sorted(i for i, s in m.stops.items() if s == stop)
        if seq in items:
            return True
        return 0 <= seq < items[0] and all(
            m.items[i].command != MavCmd.NAV_WAYPOINT for i in range(seq, items[0])
        )

    def _hovering_elsewhere(self, where: Sample, seq: int) -> None:
        """Hovering steadily at stop item ``seq``, but not where our copy has it: after
        ``REFRESH_AFTER_S`` of it, ask for the mission again (once per item): a leg's start, at rest for a
        moment, does not trigger it, and by a hover's time the ground's upload is long done."""
        since = self._elsewhere_since_ms
        if since is None:
            self._elsewhere_since_ms = where.boot_ms
            return
        if where.boot_ms - since < REFRESH_AFTER_S * 1000 or self._refreshed_at == seq:
            return
        if self.refresh(seq):
            self._refreshed_at = seq
