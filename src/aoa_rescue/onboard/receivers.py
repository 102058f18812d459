"""UWB receiver drivers behind one small interface: each turns what the receiver saw into :class:`Arrival`s,
one per pulse, with the arrival instant in GNSS time.

- :class:`SimulatedReceiver`: the scenario's emitter, noise and clock offset, fed by the position the
  autopilot reports (so one agent works against the fake vehicle, SITL, or a real drone with no receiver).
- :class:`ReplayReceiver`: arrivals recorded in a JSON-lines file, for field-log replay.
- :class:`SerialReceiver`: the line protocol of a UWB receiver on a serial port (``docs/onboard.md``).
  Receive timestamps are device ticks (40 bits at 15.65 ps on DW1000-class chips), kept as integers,
  unwrapped across the counter's roll-over, and mapped to GNSS time through sync lines that pair a tick
  count with a GNSS second (the receiver timestamps the GNSS receiver's PPS edge): the last two pairs give
  the receiver clock's rate against GNSS time and its offset.

Times of arrival on the bus are integer picoseconds since the operation's base instant plus
``T0_PS`` (``report.Measurement.toa_ps``), the same for every robot of the operation.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from fractions import Fraction
from pathlib import Path

import numpy as np

from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu
from aoa_rescue.onboard.track import Sample
from aoa_rescue.plan.scenario import LatLon, SimulationConfig, TeamConfig

__all__ = [
    "C_M_S",
    "T0_PS",
    "Arrival",
    "ReceiverNoise",
    "ReplayReceiver",
    "SerialReceiver",
    "SimulatedReceiver",
    "SyncError",
    "TickClock",
]

C_M_S = 299_792_458.0
T0_PS = 10**12  # the base starts 1 s before the operation, so every ToA is positive
DW1000_TICK_PS = 15.65  # 1 / (128 · 499.2 MHz)
DW1000_BITS = 40
MAX_RATE_PPM = 100.0  # a SYNC pair whose rate is further off nominal is refused (a crystal is ±20 ppm)


class SyncError(ValueError):
    """A SYNC line that cannot be a PPS edge of the same receiver clock."""


@dataclass(frozen=True)
class Arrival:
    """One pulse heard: the transmitter's pulse number, and when it arrived (GNSS time, Unix seconds, and
    exactly, integer picoseconds since the operation base)."""

    pulse: int
    unix_s: float
    toa_ps: int


@dataclass(frozen=True)
class ReceiverNoise:
    """The simulated receiver's errors, as lengths: each arrival's ToA noise (σ), the σ of its constant
    clock offset (drawn once per receiver), and each reported horizontal position's error per axis."""

    toa_sigma_m: float
    clock_offset_sigma_m: float = 0.0
    gnss_sigma_m: float = 0.0
    nlos_fraction: float = 0.0  # the share of arrivals that are non-line-of-sight: late by …
    nlos_excess_m: float = 0.0  # … an exponential excess path of this mean

    @classmethod
    def of_team(
        cls,
        team: TeamConfig,
        noise_factor: float = 1.0,
        nlos_fraction: float = 0.0,
        nlos_excess_m: float = 0.0,
    ) -> ReceiverNoise:
        """The team's noise model (``dtoa_sigma_m`` is the DToA's: each ToA carries 1/√2 of it), the ToA
        noise ``noise_factor`` times the planned one (``simulation.noise_factor``), and the channel's
        NLOS arrivals."""
        return cls(
            noise_factor * team.dtoa_sigma_m / math.sqrt(2.0),
            team.clock_offset_sigma_m,
            team.gnss_sigma_m,
            nlos_fraction,
            nlos_excess_m,
        )

    @classmethod
    def of_simulation(cls, team: TeamConfig, sim: SimulationConfig) -> ReceiverNoise:
        """The team's noise model as the scenario's ``[simulation]`` table alters it."""
        return cls.of_team(team, sim.noise_factor, sim.nlos_fraction, sim.nlos_excess_m)

    def toa_error_m(self, rng: np.random.Generator) -> float:
        """One arrival's ToA error: the Gaussian line-of-sight error, and for a share ``nlos_fraction``
        of arrivals a positive, exponentially distributed excess delay (a reflected path)."""
        err = float(rng.normal(0.0, self.toa_sigma_m))
        if self.nlos_fraction and float(rng.random()) < self.nlos_fraction:
            err += float(rng.exponential(self.nlos_excess_m))
        return err


class SimulatedReceiver:
    """The scenario's transmitter seen from where the autopilot says the vehicle is: the one simulated
    receiver of flights, synthetic reports (``simulation.synthetic``) and calibration tests.

    The transmitter emits pulse n at ``base + n · period`` (GNSS time). At that instant the agent asks for
    the vehicle's position (interpolated, :class:`~aoa_rescue.onboard.track.PositionTrack`); the pulse
    arrives ``|r − s| / c`` later, plus the receiver's ToA noise and its constant clock offset
    (``ReceiverNoise``); the position reported with it carries the GNSS error. Each pulse's errors are
    drawn from its own generator, seeded by ``(seed…, pulse)``: a pulse heard gets the same noise whatever
    was heard before it, at any speed-up."""

    def __init__(
        self,
        emitter: LatLon,
        period_s: float,
        base_unix_s: float,
        noise: ReceiverNoise,
        seed: tuple[int, ...],
    ) -> None:
        self.emitter, self.period_s, self.base_unix_s = emitter, period_s, base_unix_s
        self.noise, self.seed = noise, seed
        offset_rng = np.random.default_rng([*seed, 2**32 - 1])
        sigma = noise.clock_offset_sigma_m
        self.clock_offset_m = float(offset_rng.normal(0.0, sigma)) if sigma else 0.0

    def pulses_between(self, after_unix_s: float, until_unix_s: float) -> range:
        """The pulse numbers emitted in ``(after, until]``."""
        first = math.floor((after_unix_s - self.base_unix_s) / self.period_s) + 1
        last = math.floor((until_unix_s - self.base_unix_s) / self.period_s)
        return range(max(first, 0), last + 1)

    def emitted_s(self, pulse: int) -> float:
        """GNSS time pulse ``pulse`` was emitted."""
        return self.base_unix_s + pulse * self.period_s

    def hear(self, pulse: int, where: Sample) -> Arrival:
        """The arrival of ``pulse`` at a receiver at ``where`` (where it was when the pulse was emitted; the
        vehicle moves micrometres in the microseconds of flight)."""
        e, n, u = geodetic_to_enu(
            where.lat_deg, where.lon_deg, where.alt_m, self.emitter.lat_deg, self.emitter.lon_deg, 0.0
        )
        d = math.sqrt(float(e) ** 2 + float(n) ** 2 + float(u) ** 2)
        noise = self.noise.toa_error_m(np.random.default_rng([*self.seed, pulse]))
        t_emit = self.emitted_s(pulse)
        toa = (
            T0_PS
            + round(pulse * self.period_s * 1e12)
            + round((d + noise + self.clock_offset_m) / C_M_S * 1e12)
        )
        return Arrival(pulse, t_emit + d / C_M_S, toa)

    def reported(self, pulse: int, where: Sample) -> Sample:
        """The position reported with ``pulse``'s arrival: ``where`` with the GNSS error (East, North)."""
        g = self.noise.gnss_sigma_m
        if not g:
            return where
        de, dn = np.random.default_rng([*self.seed, pulse, 1]).normal(0.0, g, 2)
        lat, lon, _ = enu_to_geodetic(float(de), float(dn), 0.0, where.lat_deg, where.lon_deg)
        return replace(where, lat_deg=float(lat), lon_deg=float(lon))


class ReplayReceiver:
    """Arrivals from a JSON-lines file, one object per line: ``{"pulse": N, "unix_s": T, "toa_ps": P}``."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def arrivals(self) -> Iterator[Arrival]:
        """Every arrival in the file, in order; a bad line raises ``ValueError`` naming it."""
        with self.path.open() as f:
            for i, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    d = json.loads(line)
                    yield Arrival(int(d["pulse"]), float(d["unix_s"]), int(d["toa_ps"]))
                except (ValueError, KeyError, TypeError) as exc:
                    raise ValueError(f"{self.path}:{i}: {exc}") from None


class TickClock:
    """A wrapping tick counter mapped to GNSS time.

    ``unwrap`` extends the ``bits``-bit counter to an unbounded integer by the signed modular difference
    from the previous reading (each reading must come within half a wrap period, 8.6 s for DW1000, of the
    previous one; a reading a little earlier than the last stays a little earlier, across a wrap too).
    ``sync(ticks, unix_s)`` records that the counter read ``ticks`` at GNSS second ``unix_s``; a pair is
    refused (``SyncError``) unless both advance and their rate is within ``MAX_RATE_PPM`` of nominal. From
    two syncs on, ``unix_of(ticks)`` uses their rate (exact integer arithmetic until the final division).
    """

    def __init__(self, tick_ps: float = DW1000_TICK_PS, bits: int = DW1000_BITS) -> None:
        self.tick_ps, self.modulus = tick_ps, 1 << bits
        self._last: int | None = None
        self._syncs: list[tuple[int, Fraction]] = []

    def unwrap(self, raw: int) -> int:
        """The raw counter reading as an unwrapped tick count."""
        if not 0 <= raw < self.modulus:
            raise ValueError(f"tick reading {raw} outside the {self.modulus.bit_length() - 1}-bit counter")
        if self._last is None:
            self._last = raw
            return raw
        delta = (raw - self._last) % self.modulus
        if delta >= self.modulus // 2:
            delta -= self.modulus  # a little earlier than the last reading (jitter, reordering)
        self._last += delta
        return self._last

    def sync(self, ticks: int, unix_s: Fraction | int) -> None:
        """An unwrapped tick count at a GNSS instant (keeps the last two); ``SyncError`` for a pair whose
        ticks or seconds do not advance, or whose rate is off nominal by more than ``MAX_RATE_PPM``."""
        when = Fraction(unix_s)
        if self._syncs:
            t0, u0 = self._syncs[-1]
            if ticks <= t0 or when <= u0:
                raise SyncError(f"SYNC {ticks} at {when}: does not advance from {t0} at {u0}")
            nominal = (when - u0) * Fraction(10**12) / Fraction(str(self.tick_ps))
            ppm = abs(float(Fraction(ticks - t0) / nominal) - 1.0) * 1e6
            if ppm > MAX_RATE_PPM:
                raise SyncError(
                    f"SYNC {ticks} at {when}: rate {ppm:.0f} ppm off nominal (at most {MAX_RATE_PPM:g})"
                )
        self._syncs = [*self._syncs[-1:], (ticks, when)]

    @property
    def ready(self) -> bool:
        """Two syncs: the rate is known."""
        return len(self._syncs) == 2

    @property
    def ratio(self) -> float:
        """Receiver ticks per nominal tick (1 + the clock's error), from the last two syncs."""
        (t0, u0), (t1, u1) = self._syncs
        nominal = (u1 - u0) * Fraction(10**12) / Fraction(str(self.tick_ps))
        return float(Fraction(t1 - t0) / nominal)

    def unix_of(self, ticks: int) -> Fraction:
        """GNSS time of an unwrapped tick count, exactly, from the last two syncs."""
        (t0, u0), (t1, u1) = self._syncs
        return u0 + (u1 - u0) * Fraction(ticks - t0, t1 - t0)


class SerialReceiver:
    """Parses the receiver's lines (``docs/onboard.md``):

    - ``SYNC <ticks> <unix_seconds>``: the receiver's counter at a GNSS PPS edge (whole GNSS seconds);
    - ``RX <pulse> <ticks>``: a pulse frame received, its sequence number and receive timestamp;
    - anything else (the receiver's own messages) is counted and ignored.

    ``feed(line)`` returns the :class:`Arrival` an RX line makes once the clock is synchronised.
    """

    def __init__(self, base_unix_s: float, clock: TickClock | None = None) -> None:
        self.base_unix_s = base_unix_s
        self.clock = clock or TickClock()
        self.ignored = 0
        self.unsynced = 0
        self.bad_syncs = 0  # SYNC lines refused (``TickClock.sync``)
        self.invalid = 0  # RX lines that cannot be a measurement (a pulse < 0, before the base)

    def feed(self, line: str) -> Arrival | None:
        """One line from the receiver."""
        parts = line.split()
        try:
            if len(parts) == 3 and parts[0] == "SYNC":
                try:
                    self.clock.sync(self.clock.unwrap(int(parts[1])), int(parts[2]))
                except SyncError:
                    self.bad_syncs += 1
                return None
            if len(parts) == 3 and parts[0] == "RX":
                pulse, ticks = int(parts[1]), self.clock.unwrap(int(parts[2]))
                if not self.clock.ready:
                    self.unsynced += 1
                    return None
                when = self.clock.unix_of(ticks)
                ps = T0_PS + round((when - Fraction(str(self.base_unix_s))) * 10**12)
                if pulse < 0 or ps <= 0:
                    self.invalid += 1
                    return None
                return Arrival(pulse, float(when), int(ps))
        except ValueError:
            pass
        self.ignored += 1
        return None
