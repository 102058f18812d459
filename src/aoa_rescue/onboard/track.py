"""Where the vehicle was at an instant, in the one time base every robot shares (GNSS time).

The autopilot stamps each GLOBAL_POSITION_INT with its boot clock (``time_boot_ms``); SYSTEM_TIME pairs
that clock with GNSS time (``time_unix_usec``, 0 until the GNSS has time). :class:`TimeBase` keeps that
pairing; :class:`PositionTrack` keeps the recent samples and interpolates linearly between the two that
bracket an instant, so a measurement's position is where the receiver was when the pulse arrived, not
where the last sample happened to be (at 5 m/s and 5 Hz the latest sample can be a metre off).
"""

from __future__ import annotations

import bisect
import collections
import statistics
from dataclasses import dataclass

__all__ = ["MAX_GAP_MS", "PositionTrack", "Sample", "TimeBase"]

MAX_GAP_MS = 1000  # samples farther apart: no interpolation between them (the agent asks for 20 Hz)


@dataclass(frozen=True)
class Sample:
    """One GLOBAL_POSITION_INT: boot time (ms), position (deg, m relative to home), velocity (m/s, NED)."""

    boot_ms: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    vn_m_s: float = 0.0
    ve_m_s: float = 0.0
    vd_m_s: float = 0.0

    @property
    def speed_m_s(self) -> float:
        """3-D speed."""
        return float((self.vn_m_s**2 + self.ve_m_s**2 + self.vd_m_s**2) ** 0.5)


class TimeBase:
    """Autopilot boot time ↔ GNSS (Unix) time, from SYSTEM_TIME, filtered.

    Each SYSTEM_TIME gives one offset, GNSS − boot time. ArduPilot extrapolates GNSS time and rounds the
    boot clock to the millisecond: on the recorded ArduCopter the offsets of 171 messages spread over
    1.0 ms (consecutive ones by up to 0.6 ms), so each one alone carries that jitter. The pairing is the
    median of the last ``window`` offsets. An offset more than ``jump_s`` from it (GPS time reacquired,
    an autopilot reboot resetting its boot clock) is held as a candidate: ``confirm`` candidates in a row
    that agree within ``jump_s`` start a new pairing (``resets``, ``last_jump_s``); meanwhile ``valid`` is
    False, so nothing is stamped with a pairing that may be wrong. A lone outlier is counted
    (``outliers``) and dropped.
    """

    def __init__(self, jump_s: float = 1.0, window: int = 30, confirm: int = 3) -> None:
        self.jump_s, self.confirm = jump_s, confirm
        self._offsets: collections.deque[float] = collections.deque(maxlen=window)
        self._candidates: list[float] = []
        self._offset_s: float | None = None  # unix − boot: the median of ``_offsets``
        self.resets = 0
        self.outliers = 0
        self.last_jump_s = 0.0

    @property
    def valid(self) -> bool:
        """A GNSS time pairing is known and no jump is pending."""
        return self._offset_s is not None and not self._candidates

    def update(self, time_unix_usec: int, time_boot_ms: int) -> None:
        """Take one SYSTEM_TIME (ignored while the autopilot has no GNSS time: ``time_unix_usec`` 0)."""
        if time_unix_usec <= 0:
            return
        offset = time_unix_usec / 1e6 - time_boot_ms / 1e3
        if self._offset_s is None or abs(offset - self._offset_s) <= self.jump_s:
            if self._candidates:
                self.outliers += len(self._candidates)
                self._candidates = []
            self._offsets.append(offset)
            self._offset_s = statistics.median(self._offsets)
            return
        if self._candidates and abs(offset - self._candidates[-1]) > self.jump_s:
            self.outliers += len(self._candidates)
            self._candidates = []
        self._candidates.append(offset)
        if len(self._candidates) >= self.confirm:
            self.resets += 1
            self.last_jump_s = statistics.median(self._candidates) - self._offset_s
            self._offsets.clear()
            self._offsets.extend(self._candidates)
            self._candidates = []
            self._offset_s = statistics.median(self._offsets)

    def unix_s(self, boot_ms: float) -> float:
        """GNSS time of a boot-clock instant."""
        if self._offset_s is None:
            raise ValueError("no GNSS time yet")
        return self._offset_s + boot_ms / 1e3

    def boot_ms(self, unix_s: float) -> float:
        """Boot-clock instant of a GNSS time."""
        if self._offset_s is None:
            raise ValueError("no GNSS time yet")
        return (unix_s - self._offset_s) * 1e3


class PositionTrack:
    """The last ``keep`` position samples, in boot-time order; linear interpolation between two no more
    than ``max_gap_ms`` apart. Across a longer gap in the stream (a stalled serial port, datagrams lost)
    where the vehicle was is not known: a hover's edge interpolated over seconds of a leg put a pulse at
    a place and speed it never had."""

    def __init__(self, keep: int = 600, max_gap_ms: int = MAX_GAP_MS) -> None:
        self._samples: collections.deque[Sample] = collections.deque(maxlen=keep)
        self.max_gap_ms = max_gap_ms

    def add(self, s: Sample) -> None:
        """Append a sample; one older than the newest (a reboot, or a reordered datagram) restarts the
        track only when it is a reboot (more than 5 s older)."""
        if self._samples and s.boot_ms <= self._samples[-1].boot_ms:
            if s.boot_ms < self._samples[-1].boot_ms - 5000:
                self._samples.clear()
            else:
                return
        self._samples.append(s)

    @property
    def newest_ms(self) -> int | None:
        """Boot time of the newest sample."""
        return self._samples[-1].boot_ms if self._samples else None

    def at(self, boot_ms: float) -> Sample | None:
        """The interpolated sample at ``boot_ms``; None when no two samples bracket it (too old, or not yet
        covered: ask again after the next sample) or the two that do are more than ``max_gap_ms`` apart."""
        samples = self._samples
        if len(samples) < 2 or not samples[0].boot_ms <= boot_ms <= samples[-1].boot_ms:
            return None
        times = [s.boot_ms for s in samples]
        i = max(1, bisect.bisect_left(times, boot_ms))
        a, b = samples[i - 1], samples[i]
        if b.boot_ms - a.boot_ms > self.max_gap_ms:
            return None
        f = 0.0 if b.boot_ms == a.boot_ms else (boot_ms - a.boot_ms) / (b.boot_ms - a.boot_ms)

        def mix(x: float, y: float) -> float:
            return x + f * (y - x)

        return Sample(
            round(boot_ms),
            mix(a.lat_deg, b.lat_deg),
            mix(a.lon_deg, b.lon_deg),
            mix(a.alt_m, b.alt_m),
            mix(a.vn_m_s, b.vn_m_s),
            mix(a.ve_m_s, b.ve_m_s),
            mix(a.vd_m_s, b.vd_m_s),
        )
