"""The operation's time from the vehicles' GNSS, not the laptop's clock.

A field laptop has no NTP: minutes off is common. The agents stamp every arrival in GNSS time, so an
operation whose base (``started_s``) and time window came from the laptop would reject every report as
outside the operation (laptop behind) or see the first arrivals before the base (laptop ahead). The
autopilots' SYSTEM_TIME carries GNSS time (``time_unix_usec``, 0 until the receiver has time), and so
does each agent's live signed status (``t``, for a ground without MAVLink: ``collect``): each vehicle's
offset from the ground's clock is kept, and their median, once more than a second, corrects the
ground's clock. It is said once, when first seen.
"""

from __future__ import annotations

import statistics
from collections.abc import Hashable

__all__ = ["OFF_AFTER_S", "GnssTime"]

OFF_AFTER_S = 1.0  # a ground clock this far from GNSS time is corrected and said
EARLIEST_GNSS_S = 1_577_836_800.0  # 2020-01-01: a GNSS time before it is a receiver without a fix


class GnssTime:
    """Each vehicle's GNSS time against the ground's clock (module docstring)."""

    def __init__(self, off_after_s: float = OFF_AFTER_S) -> None:
        self.off_after_s = off_after_s
        self.offsets_s: dict[Hashable, float] = {}  # vehicle → GNSS − ground clock at receipt
        self.refused = 0  # SYSTEM_TIMEs with an impossible GNSS time
        self.said = False

    def take(self, vehicle: Hashable, gnss_s: float, ground_s: float) -> str | None:
        """One SYSTEM_TIME with GNSS time ``gnss_s`` received at ``ground_s``; returns the line to say
        when the ground's clock is first found off (else None)."""
        if not gnss_s >= EARLIEST_GNSS_S:
            self.refused += 1
            return None
        self.offsets_s[vehicle] = gnss_s - ground_s
        off = self.correction_s()
        if off == 0.0 or self.said:
            return None
        self.said = True
        way = "behind" if off > 0 else "ahead of"
        return (
            f"this computer's clock is {abs(off):.1f} s {way} the vehicles' GNSS time: "
            "the operation keeps GNSS time (set the clock, or let it sync, before the next operation)"
        )

    def offset_s(self) -> float | None:
        """The vehicles' median GNSS − ground offset (None before any vehicle has GNSS time)."""
        return statistics.median(self.offsets_s.values()) if self.offsets_s else None

    def correction_s(self) -> float:
        """What to add to the ground's clock: the median offset when over ``off_after_s``, else 0 (the
        link's latency and SITL's spread between instances stay below it)."""
        off = self.offset_s()
        return off if off is not None and abs(off) > self.off_after_s else 0.0
