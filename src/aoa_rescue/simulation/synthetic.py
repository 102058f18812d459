"""Reports and stops made without a flight, from the one simulated receiver the flights use
(``onboard.receivers.SimulatedReceiver``, its noise ``ReceiverNoise.of_team``): :func:`synthetic_reports`
a whole team's reports from the plan with no MAVLink, and :class:`SyntheticStops` thousands of
operations' averaged stops for the calibration tests, drawn directly with the same statistics (a test
holds the two against each other).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

import numpy as np

from aoa_rescue.fusion.team import PulseGroup, StopData, averaged
from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu
from aoa_rescue.onboard.receivers import ReceiverNoise, SimulatedReceiver
from aoa_rescue.onboard.track import Sample
from aoa_rescue.plan.planning import TeamPlan
from aoa_rescue.plan.scenario import LatLon, SimulationConfig, TeamConfig, VehicleConfig
from aoa_rescue.report import Measurement, ToaReport
from aoa_rescue.science.timing import C_M_S, arrival_weights

__all__ = ["EPOCH", "SyntheticStops", "ToaSensor", "synthetic_reports"]

EPOCH = datetime(2026, 1, 1, tzinfo=UTC)  # the UTC time of pulse 0 in synthetic reports


@dataclass
class ToaSensor:
    """One vehicle's reports, one per pulse heard while hovering at a stop, from the simulated receiver.

    ``stop_of_seq`` maps the mission's hover waypoint sequence numbers to stop indices; the CR's single
    hover point is stop 0. ``publish`` receives each measurement. ``epoch_utc`` is the UTC time of
    simulated time 0 (pulse 0), which stamps ``time_utc``.
    """

    team: str
    vehicle: VehicleConfig
    receiver: SimulatedReceiver
    stop_of_seq: dict[int, int]
    publish: Callable[[Measurement], object]
    sent: int = 0
    epoch_utc: datetime = EPOCH
    _last_pulse: int = field(default=-1)

    @classmethod
    def for_team(
        cls,
        team: TeamConfig,
        vehicle: VehicleConfig,
        emitter: LatLon,
        sim: SimulationConfig,
        stop_of_seq: dict[int, int],
        publish: Callable[[Measurement], object],
        seed: tuple[int, ...],
        epoch_utc: datetime = EPOCH,
    ) -> ToaSensor:
        """The sensor with the team's noise model (``ReceiverNoise.of_team``, the simulation's
        ``noise_factor``), its generators seeded by ``seed``."""
        receiver = SimulatedReceiver(
            emitter, sim.pulse_period_s, 0.0, ReceiverNoise.of_simulation(team, sim), seed
        )
        return cls(team.name, vehicle, receiver, stop_of_seq, publish, epoch_utc=epoch_utc)

    @property
    def clock_offset_m(self) -> float:
        """This receiver's constant clock offset, as a length."""
        return self.receiver.clock_offset_m

    def on_position(
        self,
        t_sim_s: float,
        lat: float,
        lon: float,
        alt: float,
        hovering_seq: int | None,
        hover_since_s: float | None = None,
    ) -> None:
        """Called after every physics step: report each pulse emitted since the last step while hovering
        (``hover_since_s``: when the hold began, so a long step that started mid-leg adds no early pulse)."""
        period = self.receiver.period_s
        pulse = math.floor(t_sim_s / period)
        if hovering_seq is None or hovering_seq not in self.stop_of_seq:
            self._last_pulse = pulse
            return
        if hover_since_s is not None:
            self._last_pulse = max(self._last_pulse, math.ceil(hover_since_s / period - 1e-9) - 1)
        for p in range(self._last_pulse + 1, pulse + 1):
            self.publish(self.report(p, lat, lon, alt, self.stop_of_seq[hovering_seq]))
        self._last_pulse = pulse

    def report(self, pulse: int, lat: float, lon: float, alt: float, stop: int) -> Measurement:
        """The measurement of ``pulse`` heard at (lat, lon, alt) at ``stop``."""
        where = Sample(0, lat, lon, alt)
        arrival = self.receiver.hear(pulse, where)
        shown = self.receiver.reported(pulse, where)
        self.sent += 1
        t_emit = pulse * self.receiver.period_s
        when = (self.epoch_utc + timedelta(seconds=t_emit)).isoformat().replace("+00:00", "Z")
        return Measurement(
            self.team,
            self.vehicle.name,
            self.vehicle.role.value,
            stop,
            pulse,
            arrival.toa_ps,
            round(shown.lat_deg, 9),
            round(shown.lon_deg, 9),
            round(alt, 3),
            when,
        )


def synthetic_reports(
    team: TeamConfig,
    plan: TeamPlan,
    emitter: LatLon,
    sim: SimulationConfig,
    rng: np.random.Generator,
    skip_stops: frozenset[int] = frozenset(),
    op: str = "synthetic",
) -> list[ToaReport]:
    """Every report a team would send flying its plan exactly: pulses during each hover, CR throughout
    (unsigned, operation ``op``, numbered per vehicle in the order made)."""
    per_stop = max(1, int(team.hover_s // sim.pulse_period_s))
    c = team.center
    reports: list[Measurement] = []
    cr = team.center_vehicle
    base = tuple(
        int(x) for x in rng.integers(0, 2**32, 2)
    )  # the receivers' seeds, from the caller's generator
    sensors = {
        v.name: ToaSensor.for_team(team, v, emitter, sim, {0: 0}, reports.append, (*base, v.sysid))
        for v in team.vehicles
    }
    pulse = 0
    for k in range(plan.stops):
        pulses = range(pulse, pulse + per_stop)
        pulse += per_stop + 2  # the leg to the next stop takes a couple of pulses
        for m, er in enumerate(team.explorers):
            if k in skip_stops:
                continue
            e, n = plan.stops_en_m[k, m]
            lat, lon, _ = enu_to_geodetic(e, n, 0.0, c.lat_deg, c.lon_deg)
            for p in pulses:
                reports.append(sensors[er.name].report(p, float(lat), float(lon), team.altitude_m, k))
        for p in pulses:
            reports.append(sensors[cr.name].report(p, c.lat_deg, c.lon_deg, team.altitude_m, 0))
    seqs: dict[str, int] = {}
    out = []
    for meas in reports:
        seqs[meas.vehicle] = seqs.get(meas.vehicle, 0) + 1
        out.append(ToaReport.of(meas, op, seqs[meas.vehicle]))
    return out


@dataclass(frozen=True)
class SyntheticStops:
    """What :func:`stop_data` makes of :func:`synthetic_reports`, drawn directly (≈1000× faster) with the
    same statistics: per pulse each robot's ToA error and reported-position error, per operation each
    receiver's clock offset. The geometry is computed once (:meth:`of`); :meth:`draw` makes one
    operation's stops. For the calibration tests, which need thousands of operations."""

    team: TeamConfig
    er_true: np.ndarray  # (K, M, 3) East/North/Up at the reference point
    cr_true: np.ndarray  # (3,)
    emitter: np.ndarray  # (3,)
    per_stop: int
    noise_factor: float = 1.0  # ``simulation.noise_factor``: the ToA noise in multiples of the planned one
    nlos_fraction: float = 0.0  # ``simulation.nlos_fraction``: arrivals late by an exponential excess
    nlos_excess_m: float = 0.0  # ``simulation.nlos_excess_m``: that excess's mean, as a length

    @classmethod
    def of(
        cls,
        team: TeamConfig,
        plan: TeamPlan,
        emitter: LatLon,
        sim: SimulationConfig,
        ref: LatLon | None = None,
    ) -> SyntheticStops:
        """The team's true geometry in East/North/Up at ``ref`` (default: its centre)."""
        c, ref = team.center, ref or team.center
        K, M = plan.stops, len(team.explorers)
        er_true = np.empty((K, M, 3))
        for k in range(K):
            for m in range(M):
                e, n = plan.stops_en_m[k, m]
                lat, lon, _ = enu_to_geodetic(e, n, 0.0, c.lat_deg, c.lon_deg)
                er_true[k, m] = _enu(float(lat), float(lon), team.altitude_m, ref)
        return cls(
            team,
            er_true,
            _enu(c.lat_deg, c.lon_deg, team.altitude_m, ref),
            _enu(emitter.lat_deg, emitter.lon_deg, 0.0, ref),
            max(1, int(team.hover_s // sim.pulse_period_s)),
            sim.noise_factor,
            sim.nlos_fraction,
            sim.nlos_excess_m,
        )

    def draw(self, rng: np.random.Generator) -> list[StopData]:
        """One operation's averaged stops (the report path's robust average, ``fusion.team.averaged``)."""
        return averaged(self.draw_groups(rng))

    def draw_groups(self, rng: np.random.Generator) -> list[PulseGroup]:
        """One operation's per-pulse DToAs, per stop and explorer, before averaging."""
        t = self.team
        K, M, _ = self.er_true.shape
        noise = ReceiverNoise.of_team(t, self.noise_factor, self.nlos_fraction, self.nlos_excess_m)
        sigma, g, b = noise.toa_sigma_m, noise.gnss_sigma_m, noise.clock_offset_sigma_m
        offsets = rng.normal(0.0, b, M + 1) if b else np.zeros(M + 1)  # [CR, ER 1, …]
        per_pulse = rng.normal(0.0, sigma, (K, M + 1, self.per_stop))
        if noise.timing_sigma_ns:  # each receiver's PPS fit at each stop (``science.timing``)
            per_pulse = per_pulse + self._timing_m(rng, noise.timing_sigma_ns, (K, M + 1))
        if noise.nlos_fraction:
            late = rng.random(per_pulse.shape) < noise.nlos_fraction
            per_pulse = per_pulse + late * rng.exponential(noise.nlos_excess_m, per_pulse.shape)
        pos_err = np.zeros((K, M + 1, 3))
        if g:
            pos_err[..., :2] = rng.normal(0.0, g, (K, M + 1, self.per_stop, 2)).mean(axis=2)
        r_cr = float(np.linalg.norm(self.cr_true - self.emitter))
        r_er = np.linalg.norm(self.er_true - self.emitter, axis=2)  # (K, M)
        names = tuple(v.name for v in t.explorers)
        pulses = tuple(range(self.per_stop))
        groups = []
        for k in range(K):
            cr_pos = self.cr_true + pos_err[k, 0]
            for m in range(M):
                dtoa = (
                    (r_cr - r_er[k, m])
                    + (per_pulse[k, 0] - per_pulse[k, m + 1])
                    + (offsets[0] - offsets[m + 1])
                )
                groups.append(
                    PulseGroup(k, names[m], pulses, dtoa, self.er_true[k, m] + pos_err[k, m + 1], cr_pos)
                )
        return groups

    def _timing_m(self, rng: np.random.Generator, sigma_ns: float, shape: tuple[int, int]) -> np.ndarray:
        """Per stop and receiver, its P arrivals' mapping errors (m): fresh PPS edges per stop (stops a
        transit apart), the arrivals at a random phase against the PPS, through the fit's weights."""
        period = self.team.pulse_period_s
        out = np.empty((*shape, self.per_stop))
        for k in range(shape[0]):
            _, W = arrival_weights(float(rng.random()) + period * np.arange(self.per_stop))
            edges = rng.normal(0.0, sigma_ns * 1e-9 * C_M_S, (shape[1], W.shape[1]))
            out[k] = edges @ W.T
        return out


def _enu(lat: float, lon: float, alt: float, ref: LatLon) -> np.ndarray:
    e, n, u = geodetic_to_enu(lat, lon, alt, ref.lat_deg, ref.lon_deg)
    return np.array([float(e), float(n), float(u)])
