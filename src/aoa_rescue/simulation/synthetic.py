"""The simulated UWB receiver: the true spherical-wave time of arrival of each pulse, plus noise.

The emitter (on the ground at a true WGS84 position) emits pulse n at t = n · period in the team's time
base. A receiver at true position r hears it at t + |r − s|/c, plus its ToA noise (``toa_sigma_m`` as a
length: the team's ``dtoa_sigma_m`` / √2, the one noise model the design and the fusion use too), plus its
constant clock offset (drawn once per operation with the team's ``clock_offset_sigma_m``). It needs only a position stream. The reported position can carry a GNSS error.
Flights use the onboard agent's receiver (``onboard.sensors.SimulatedReceiver``, same model); this one
makes reports without a flight: :func:`synthetic_reports` a whole team's from the plan with no MAVLink,
and :class:`SyntheticStops` thousands of operations' stops for the calibration tests.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

import numpy as np

from aoa_rescue.fusion.team import StopData
from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu
from aoa_rescue.plan.planning import TeamPlan
from aoa_rescue.plan.scenario import LatLon, SimulationConfig, TeamConfig, VehicleConfig
from aoa_rescue.report import Measurement, ToaReport

__all__ = ["SyntheticStops", "ToaSensor", "synthetic_reports", "toa_ps"]

C_M_S = 299_792_458.0
EPOCH = datetime(2026, 1, 1, tzinfo=UTC)
T0_PS = 10**12  # the time base starts 1 s before pulse 0, so every ToA is positive


def toa_ps(t_emit_s: float, distance_m: float, noise_m: float, clock_offset_m: float = 0.0) -> int:
    """Integer picoseconds of arrival: emission + (distance + noise + clock offset) / c."""
    return T0_PS + round(t_emit_s * 1e12) + round((distance_m + noise_m + clock_offset_m) / C_M_S * 1e12)


def _distance_m(lat: float, lon: float, alt: float, emitter: LatLon) -> float:
    e, n, u = geodetic_to_enu(lat, lon, alt, emitter.lat_deg, emitter.lon_deg, 0.0)
    return float(math.sqrt(float(e) ** 2 + float(n) ** 2 + float(u) ** 2))


@dataclass
class ToaSensor:
    """Turns a vehicle's position stream into ToA measurements, one per pulse heard while hovering at a stop.

    ``stop_of_seq`` maps the mission's hover waypoint sequence numbers to stop indices; the CR's single
    hover point is stop 0. ``publish`` receives each measurement. ``epoch_utc`` is the UTC time of
    simulated time 0 (pulse 0), which stamps ``time_utc``.
    """

    team: str
    vehicle: VehicleConfig
    emitter: LatLon
    sim: SimulationConfig
    stop_of_seq: dict[int, int]
    publish: Callable[[Measurement], object]
    rng: np.random.Generator
    toa_sigma_m: float  # this receiver's ToA error as a length: the team's dtoa_sigma_m / √2
    gnss_sigma_m: float = 0.0
    clock_offset_m: float = 0.0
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
        rng: np.random.Generator,
        epoch_utc: datetime = EPOCH,
    ) -> ToaSensor:
        """The sensor with the team's noise model; its clock offset is drawn here, once, from ``rng``."""
        offset = float(rng.normal(0.0, team.clock_offset_sigma_m)) if team.clock_offset_sigma_m else 0.0
        return cls(
            team.name,
            vehicle,
            emitter,
            sim,
            stop_of_seq,
            publish,
            rng,
            team.dtoa_sigma_m / math.sqrt(2.0),
            gnss_sigma_m=team.gnss_sigma_m,
            clock_offset_m=offset,
            epoch_utc=epoch_utc,
        )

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
        pulse = math.floor(t_sim_s / self.sim.pulse_period_s)
        if hovering_seq is None or hovering_seq not in self.stop_of_seq:
            self._last_pulse = pulse
            return
        if hover_since_s is not None:
            self._last_pulse = max(
                self._last_pulse, math.ceil(hover_since_s / self.sim.pulse_period_s - 1e-9) - 1
            )
        for p in range(self._last_pulse + 1, pulse + 1):
            self.publish(self._report(p, lat, lon, alt, self.stop_of_seq[hovering_seq]))
        self._last_pulse = pulse

    def _report(self, pulse: int, lat: float, lon: float, alt: float, stop: int) -> Measurement:
        t_emit = pulse * self.sim.pulse_period_s
        d = _distance_m(lat, lon, alt, self.emitter)
        toa = toa_ps(t_emit, d, float(self.rng.normal(0.0, self.toa_sigma_m)), self.clock_offset_m)
        if self.gnss_sigma_m > 0:
            de, dn = self.rng.normal(0.0, self.gnss_sigma_m, 2)
            la, lo, _ = enu_to_geodetic(de, dn, 0.0, lat, lon)
            lat, lon = float(la), float(lo)
        self.sent += 1
        when = (self.epoch_utc + timedelta(seconds=t_emit)).isoformat().replace("+00:00", "Z")
        return Measurement(
            self.team,
            self.vehicle.name,
            self.vehicle.role.value,
            stop,
            pulse,
            toa,
            round(lat, 9),
            round(lon, 9),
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
    sensors = {
        v.name: ToaSensor.for_team(team, v, emitter, sim, {0: 0}, reports.append, rng) for v in team.vehicles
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
                reports.append(sensors[er.name]._report(p, float(lat), float(lon), team.altitude_m, k))
        for p in pulses:
            reports.append(sensors[cr.name]._report(p, c.lat_deg, c.lon_deg, team.altitude_m, 0))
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
        )

    def draw(self, rng: np.random.Generator) -> list[StopData]:
        """One operation's averaged stops."""
        t = self.team
        K, M, _ = self.er_true.shape
        sigma, g, b = t.dtoa_sigma_m / math.sqrt(2.0), t.gnss_sigma_m, t.clock_offset_sigma_m
        offsets = rng.normal(0.0, b, M + 1) if b else np.zeros(M + 1)  # [CR, ER 1, …]
        per_pulse = rng.normal(0.0, sigma, (K, M + 1, self.per_stop))
        toa_err = per_pulse.mean(axis=2)
        dev = per_pulse - toa_err[..., None]  # each pulse's DToA minus the stop's mean: CR's minus ER's
        scatter = ((dev[:, :1, :] - dev[:, 1:, :]) ** 2).sum(axis=(1, 2))
        pos_err = np.zeros((K, M + 1, 3))
        if g:
            pos_err[..., :2] = rng.normal(0.0, g, (K, M + 1, self.per_stop, 2)).mean(axis=2)
        r_cr = float(np.linalg.norm(self.cr_true - self.emitter))
        r_er = np.linalg.norm(self.er_true - self.emitter, axis=2)  # (K, M)
        names = tuple(v.name for v in t.explorers)
        pulses = (frozenset(range(self.per_stop)),) * M
        out = []
        for k in range(K):
            cr_pos = self.cr_true + pos_err[k, 0]
            er_pos = self.er_true[k] + pos_err[k, 1:]
            dtoa = (r_cr - r_er[k]) + (toa_err[k, 0] - toa_err[k, 1:]) + (offsets[0] - offsets[1:])
            out.append(
                StopData(
                    k,
                    names,
                    (er_pos - cr_pos)[:, :2],
                    dtoa,
                    pulses,
                    er_pos,
                    np.tile(cr_pos, (M, 1)),
                    float(scatter[k]),
                    M * (self.per_stop - 1),
                )
            )
        return out


def _enu(lat: float, lon: float, alt: float, ref: LatLon) -> np.ndarray:
    e, n, u = geodetic_to_enu(lat, lon, alt, ref.lat_deg, ref.lon_deg)
    return np.array([float(e), float(n), float(u)])
