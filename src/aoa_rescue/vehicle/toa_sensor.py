"""The simulated UWB receiver: the true spherical-wave time of arrival of each pulse, plus noise.

The emitter (on the ground at a true WGS84 position) emits pulse n at t = n · period in the team's time
base. A receiver at true position r hears it at t + |r − s|/c, plus its ToA noise (``toa_sigma_m`` as a
length), plus optionally a constant clock offset. It needs only a position stream, so it rides on the
fake vehicle here but could ride on any vehicle. The reported position can carry a GNSS error.
:func:`synthetic_reports` produces a whole team's reports from the plan with no MAVLink (for tests).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

import numpy as np

from ..geodesy import enu_to_geodetic, geodetic_to_enu
from ..planning import TeamPlan
from ..report import Measurement, ToaReport
from ..scenario import LatLon, SimulationConfig, TeamConfig, VehicleConfig

__all__ = ["ToaSensor", "synthetic_reports", "toa_ps"]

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
    gnss_sigma_m: float = 0.0
    clock_offset_m: float = 0.0
    sent: int = 0
    epoch_utc: datetime = EPOCH
    _last_pulse: int = field(default=-1)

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
        toa = toa_ps(t_emit, d, float(self.rng.normal(0.0, self.sim.toa_sigma_m)), self.clock_offset_m)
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
    pulse = 0
    for k in range(plan.stops):
        pulses = range(pulse, pulse + per_stop)
        pulse += per_stop + 2  # the leg to the next stop takes a couple of pulses
        for m, er in enumerate(team.explorers):
            if k in skip_stops:
                continue
            e, n = plan.stops_en_m[k, m]
            lat, lon, _ = enu_to_geodetic(e, n, 0.0, c.lat_deg, c.lon_deg)
            s = ToaSensor(team.name, er, emitter, sim, {0: k}, reports.append, rng)
            for p in pulses:
                reports.append(s._report(p, float(lat), float(lon), team.altitude_m, k))
        s = ToaSensor(team.name, cr, emitter, sim, {0: 0}, reports.append, rng)
        for p in pulses:
            reports.append(s._report(p, c.lat_deg, c.lon_deg, team.altitude_m, 0))
    seqs: dict[str, int] = {}
    out = []
    for meas in reports:
        seqs[meas.vehicle] = seqs.get(meas.vehicle, 0) + 1
        out.append(ToaReport.of(meas, op, seqs[meas.vehicle]))
    return out
