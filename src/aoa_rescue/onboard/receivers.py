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
from aoa_rescue.science.timing import FIT_EDGES, arrival_weights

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
MAX_QERR_PS = 1_000_000  # a qErr beyond 1 µs is not a quantisation error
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
    timing_sigma_ns: float = 0.0  # each PPS edge's jitter after qErr: the time transfer's error source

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
            team.timing_sigma_ns,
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
        t_arrive = t_emit + d / C_M_S
        toa = (
            T0_PS
            + round(pulse * self.period_s * 1e12)
            + round((d + noise + self.clock_offset_m + self.mapping_error_m(t_arrive)) / C_M_S * 1e12)
        )
        return Arrival(pulse, t_arrive, toa)

    def edge_jitter_s(self, second: int) -> float:
        """The PPS edge of GNSS second ``second`` is this late (after qErr): drawn from its own seed."""
        sigma = self.noise.timing_sigma_ns * 1e-9
        return float(np.random.default_rng([*self.seed, 2**32 - 2, second % (1 << 62)]).normal(0.0, sigma))

    def mapping_error_m(self, unix_s: float) -> float:
        """How far (as a length) the receiver's PPS fit puts an arrival at GNSS time ``unix_s``: the fit's
        line through the jittered edges of the last ``FIT_EDGES`` seconds, evaluated there (the filter
        of ``TickClock``; ``science.timing`` gives its variance)."""
        if not self.noise.timing_sigma_ns:
            return 0.0
        edges, W = arrival_weights(np.array([unix_s]))
        jitter = np.array([self.edge_jitter_s(int(j)) for j in edges])
        return float(W[0] @ jitter) * C_M_S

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
    """A wrapping tick counter mapped to GNSS time by a filter over the last PPS edges.

    ``unwrap`` extends the ``bits``-bit counter to an unbounded integer by the signed modular difference
    from the previous reading (each reading must come within half a wrap period, 8.6 s for DW1000, of the
    previous one; a reading a little earlier than the last stays a little earlier, across a wrap too).
    ``sync(ticks, unix_s, qerr_ps)`` records that the counter read ``ticks`` at the PPS edge of GNSS second
    ``unix_s``, the edge being ``qerr_ps`` late (the quantisation error a timing GNSS receiver reports
    with each pulse, u-blox TIM-TP). A pair is refused (``SyncError``) unless both advance and their rate
    is within ``MAX_RATE_PPM`` of nominal; from three edges on, an edge further than ``GATE_S`` from the
    fit of the others is an outlier, refused (``RESET_AFTER`` refused edges in a row that agree among
    themselves are a new clock, a receiver reset: the filter starts again from them). ``unix_of(ticks)`` maps a tick count through the least-squares line
    (offset and rate) of the last ``FIT_EDGES`` edges: with a PPS jittering by σ_j, two edges placed an
    arrival half a second past the last one within ≈ 1.6 σ_j, eight within ≈ 0.5 σ_j. ``age_s`` says how
    far past the last edge a tick count is: beyond ``STALE_S`` the mapping is not trusted.
    """

    FIT_EDGES = FIT_EDGES  # the noise model's (``science.timing``)
    GATE_S = 250e-9
    RESET_AFTER = 3
    STALE_S = 3.0

    def __init__(self, tick_ps: float = DW1000_TICK_PS, bits: int = DW1000_BITS) -> None:
        self.tick_ps, self.modulus = tick_ps, 1 << bits
        self._last: int | None = None
        self._syncs: list[tuple[int, Fraction]] = []
        self._refused: list[tuple[int, Fraction]] = []  # the last edges refused, while they agree
        self._fit: tuple[int, Fraction, float, float] | None = None  # (t_ref, u_ref, offset s, s per tick)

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

    def sync(self, ticks: int, unix_s: Fraction | int, qerr_ps: int = 0) -> None:
        """A PPS edge (class docstring); ``SyncError`` for an edge that cannot be this clock's. Whatever
        the reason, ``RESET_AFTER`` such edges in a row mean the clock itself changed (a receiver reset,
        a new counter): the filter starts again from the newest one."""
        when = Fraction(unix_s) + Fraction(qerr_ps, 10**12)
        why = self._inconsistent(self._syncs, ticks, when, gate=True)
        if why is not None:
            # refused edges that agree among themselves (advance at a crystal's rate) are a new clock
            c = self._refused
            c = [*c, (ticks, when)] if c and self._inconsistent(c, ticks, when) is None else [(ticks, when)]
            self._refused = c
            if len(c) < self.RESET_AFTER:
                raise SyncError(f"SYNC {ticks} at {when}: {why}")
            self._syncs = c[:-1]
        self._refused = []
        self._syncs = [*self._syncs[-(self.FIT_EDGES - 1) :], (ticks, when)]
        self._fit = self._fitted() if len(self._syncs) >= 2 else None

    def _inconsistent(
        self, kept: list[tuple[int, Fraction]], ticks: int, when: Fraction, gate: bool = False
    ) -> str | None:
        """Why an edge cannot follow ``kept`` (None: it can); ``gate``: also against the fit."""
        if not kept:
            return None
        t0, u0 = kept[-1]
        if ticks <= t0 or when <= u0:
            return f"does not advance from {t0} at {u0}"
        nominal = (when - u0) * Fraction(10**12) / Fraction(str(self.tick_ps))
        ppm = abs(float(Fraction(ticks - t0) / nominal) - 1.0) * 1e6
        if ppm > MAX_RATE_PPM:
            return f"rate {ppm:.0f} ppm off nominal (at most {MAX_RATE_PPM:g})"
        if gate and len(kept) >= 3:
            off = float(self.unix_of(ticks) - when)
            if abs(off) > self.GATE_S:
                return f"{off * 1e9:.0f} ns off the PPS fit"
        return None

    def _fitted(self) -> tuple[int, Fraction, float, float]:
        """Least squares of GNSS time on ticks over the kept edges, relative to the newest one."""
        t_ref, u_ref = self._syncs[-1]
        x = np.array([float(t - t_ref) for t, _ in self._syncs])
        y = np.array([float(u - u_ref) for _, u in self._syncs])
        xm, ym = x.mean(), y.mean()
        slope = float(np.sum((x - xm) * (y - ym)) / np.sum((x - xm) ** 2))
        return t_ref, u_ref, float(ym - slope * xm), slope

    @property
    def ready(self) -> bool:
        """Two edges at least: the rate is known."""
        return self._fit is not None

    @property
    def ratio(self) -> float:
        """Receiver ticks per nominal tick (1 + the clock's error), from the fit."""
        assert self._fit is not None
        return self.tick_ps * 1e-12 / self._fit[3]

    def age_s(self, ticks: int) -> float:
        """How far (GNSS seconds, nominal) a tick count lies past the newest edge."""
        if not self._syncs:
            return math.inf
        return (ticks - self._syncs[-1][0]) * self.tick_ps * 1e-12

    def unix_of(self, ticks: int) -> Fraction:
        """GNSS time of an unwrapped tick count through the fitted line (picosecond resolution)."""
        assert self._fit is not None
        t_ref, u_ref, offset, slope = self._fit
        return u_ref + Fraction(round((offset + slope * (ticks - t_ref)) * 1e12), 10**12)


class SerialReceiver:
    """Parses the receiver's lines (``docs/onboard.md``):

    - ``SYNC <ticks> <unix_seconds> [<qerr_ps>]``: the receiver's counter at a GNSS PPS edge (whole GNSS
      seconds), with the edge's quantisation error when the timing receiver gives it;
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
        self.stale = 0  # RX lines more than ``TickClock.STALE_S`` past the last PPS edge: not measured
        self.invalid = 0  # RX lines that cannot be a measurement (a pulse < 0, before the base)

    def feed(self, line: str) -> Arrival | None:
        """One line from the receiver."""
        parts = line.split()
        try:
            if len(parts) in (3, 4) and parts[0] == "SYNC":
                qerr = int(parts[3]) if len(parts) == 4 else 0
                if abs(qerr) > MAX_QERR_PS:
                    raise ValueError(f"qErr {qerr} ps")
                try:
                    self.clock.sync(self.clock.unwrap(int(parts[1])), int(parts[2]), qerr)
                except SyncError:
                    self.bad_syncs += 1
                return None
            if len(parts) == 3 and parts[0] == "RX":
                pulse, ticks = int(parts[1]), self.clock.unwrap(int(parts[2]))
                if not self.clock.ready:
                    self.unsynced += 1
                    return None
                if self.clock.age_s(ticks) > self.clock.STALE_S:
                    self.stale += 1  # the PPS has stopped: an extrapolated clock is not a measurement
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
