"""One team's AoA from its ToA reports: pair CR and ER per pulse, average per stop, estimate.

At stop k, ER m's DToA for pulse p is c·(T_C,p − T_m,p) (metres; positive when the ER is nearer the
emitter, the science convention). Pulses are averaged *as delays* over the set P_m(k) of pulses both
heard. The team's noise model (the scenario's, the one the design and the simulation use) has three
parts: each robot's ToA error σ_E = σ_C = dtoa_sigma_m/√2 per pulse; the error σ_g of each reported
horizontal position (per axis, independent per report), which enters a DToA as u·δp and so adds σ_g² to
each robot's per-pulse variance; and each receiver's constant clock offset b (σ_b, one draw per
operation), which adds b_C − b_m to every DToA of ER m at every stop. The averaged DToAs then have

    var(d̄_m) = (s_E² + s_C²) / |P_m| + 2σ_b²,
    cov(d̄_m(k), d̄_m'(k')) = s_C² · |P_m ∩ P_m'| / (|P_m|·|P_m'|) [same stop] + σ_b² (1 + [m = m']),

with s² = σ² + σ_g², since every ER's DToA of a pulse shares that pulse's CR error and every DToA of a
team shares the CR's clock. ER positions are the *reported* ones,
relative to the CR's reported position, in East/North at the team's centre. The estimator: exact global
ML for every formation. (The paper's TRF estimator, GLS/BLUE of eq. 10, reaches the CRLB only when S is
isotropic; with the CR's error shared by both ERs it is not, and GLS was up to 11 % worse in variance
than ML on the demo's two-stop TRF, while its σ was printed from the CRLB: too narrow.)

One interval rule, whatever the noise: σ (the ToA part of the model above) is the one-pulse noise the
data show, σ̂ from the pulses' scatter about each stop's robust DToA (``science.robust``: a skipped
Huber M-estimate, so a late NLOS arrival neither moves a stop nor hides in its σ), with ν′ degrees of
freedom (Satterthwaite: the explorers' scatters share the CR's errors, ν′ ≤ ν; the scenario's GNSS and
clock terms count as known). The interval's level is that of a t with ν′ (one parameter) or an F
(two). When σ̂ rejects the planned σ at 1 % a note says so. The bearing is the plane-wave ML where the
plane wave's bias over the scenario's range span is below 0.3 σ, else the profile-likelihood interval of
the spherical model with the range and the ground's height as nuisances (``science.nearfield``); the
published bearing is the interval's centre and σ its half-width / 1.96. A pulse whose DToA no geometry
allows is dropped here, whichever of its two reports came first, and counted.
"""

from __future__ import annotations

import enum
import functools
import math
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import stats

from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.plan.scenario import LatLon, Role, TeamConfig
from aoa_rescue.report import ToaReport
from aoa_rescue.science.angles import phi_rad_to_bearing_deg
from aoa_rescue.science.estimators import mirror_candidate, mle_design
from aoa_rescue.science.measurement import ToaNoise
from aoa_rescue.science.nearfield import RangeSpan, plane_wave_bias_rad, profile_bearing
from aoa_rescue.science.robust import robust_stops
from aoa_rescue.science.timing import edge_var_m2, scatter_factor, stop_timing_var_m2

__all__ = [
    "EstimateStatus",
    "PulseGroup",
    "StopData",
    "TeamEstimate",
    "averaged",
    "estimate_stops",
    "estimate_team",
    "interval_level",
    "stacked",
    "stop_data",
]

C_M_PER_PS = 299_792_458.0e-12
Z95 = 1.959963984540054
NOISE_TEST_P = 0.01  # the scatter's χ² test: a planned noise too small at this level is replaced by σ̂
MIN_NOISE_RATIO = 0.01  # σ̂² at least this × the planned (the time transfer taken out of a tiny scatter)
AMBIGUITY_DCHI2 = 10.83  # χ²₁(0.999): a mirror candidate that fits less well than this is not excluded
PLANE_WAVE_BIAS_MAX = 0.3  # the plane wave stands in for the spherical model while its bias is below this × σ
IMPOSSIBLE_SIGMAS = 10.0  # a DToA beyond the receivers' distance by more than this many σ is not physics
RANGE_WIDENS = 1.5  # say the range is unknown when it widens the interval more than this


class EstimateStatus(enum.Enum):
    """Whether there is an estimate yet."""

    NO_DATA = "no_data"
    ESTIMATE = "estimate"


@dataclass(frozen=True)
class StopData:
    """The averaged DToAs of one stop: per ER with data, position relative to the CR and pulses used."""

    stop: int
    explorers: tuple[str, ...]
    positions_m: np.ndarray  # (n, 2) East/North of each ER relative to the CR
    dtoa_m: np.ndarray  # (n,)
    pulses: tuple[frozenset[int], ...]
    er_enu_m: np.ndarray  # (n, 3) each ER's mean position, East/North/Up at the reference point
    cr_enu_m: np.ndarray  # (n, 3) the CR's mean position over the same pulses
    scatter_m2: float = 0.0  # the one-pulse noise the data show (σ̂², ``science.robust``) × scatter_dof
    scatter_dof: float = 0  # Σ over ERs of (pulses − 1), less for a heavy tail (``science.robust``)
    rejected: int = 0  # pulses the robust estimate rejected as outliers (beyond 5 σ of the pooled scale)
    impossible: int = 0  # pulses dropped because the DToA exceeded the two receivers' distance


@dataclass(frozen=True)
class TeamEstimate:
    """A team's bearing to the emitter and its uncertainty, after the stops received so far.

    Attributes:
        bearing_deg: degrees clockwise from true North; std_deg its standard error (√CRLB at the estimate);
        ci95_deg: (low, high) bearings of the 95 % interval; stops_used and pulses_used: the data behind it;
        missing_stops: planned stops without usable data (0-based); ambiguous: mirror solution as good.
    """

    team: str
    status: EstimateStatus
    phi_rad: float = math.nan
    std_rad: float = math.nan
    stops_used: tuple[int, ...] = ()
    pulses_used: int = 0
    missing_stops: tuple[int, ...] = ()
    ambiguous: bool = False
    estimator: str = ""
    warnings: tuple[str, ...] = field(default=())
    mirror_phi_rad: float = math.nan  # when ambiguous: the other candidate the data cannot exclude
    noise_sigma_m: float = math.nan  # the one-pulse DToA noise the interval uses (σ̂ from the scatter)
    noise_dof: float = math.inf  # its degrees of freedom (∞: the planned noise)

    @property
    def mirror_bearing_deg(self) -> float | None:
        """When ambiguous, the other candidate bearing (degrees from North), else None."""
        if not self.ambiguous or not math.isfinite(self.mirror_phi_rad):
            return None
        return float(phi_rad_to_bearing_deg(self.mirror_phi_rad))

    @property
    def bearing_deg(self) -> float:
        """Bearing from true North, degrees in [0, 360)."""
        return float(phi_rad_to_bearing_deg(self.phi_rad))

    def candidates(self) -> tuple[TeamEstimate, ...]:
        """The bearings the data allow: this one, and when ambiguous its mirror too (each drawn alike)."""
        if self.mirror_bearing_deg is None:
            return (self,)
        return (self, replace(self, phi_rad=self.mirror_phi_rad, mirror_phi_rad=self.phi_rad))

    @property
    def std_deg(self) -> float:
        """Standard error, degrees."""
        return math.degrees(self.std_rad)

    @property
    def ci95_deg(self) -> tuple[float, float]:
        """The 95 % interval as (low, high) bearings (low may exceed high across North)."""
        half = Z95 * self.std_deg
        return ((self.bearing_deg - half) % 360.0, (self.bearing_deg + half) % 360.0)

    def to_json(self) -> dict[str, object]:
        """The body published on ``aoa/v1/<team>/estimate`` and stored."""
        ok = self.status is EstimateStatus.ESTIMATE
        return {
            "v": 1,
            "team": self.team,
            "status": self.status.value,
            "bearing_deg": round(self.bearing_deg, 4) if ok else None,
            "std_deg": round(self.std_deg, 4) if ok else None,
            "ci95_deg": [round(x, 4) for x in self.ci95_deg] if ok else None,
            "stops_used": list(self.stops_used),
            "pulses_used": self.pulses_used,
            "missing_stops": list(self.missing_stops),
            "ambiguous": self.ambiguous,
            "mirror_bearing_deg": None
            if self.mirror_bearing_deg is None
            else round(self.mirror_bearing_deg, 4),
            "estimator": self.estimator,
            "warnings": list(self.warnings),
        }


@dataclass(frozen=True)
class PulseGroup:
    """One (stop, explorer)'s paired pulses before averaging: their numbers, per-pulse DToAs (metres)
    and the ER's and CR's mean positions (East/North/Up) over them."""

    stop: int
    explorer: str
    pulses: tuple[int, ...]
    dtoa_m: np.ndarray
    er_enu_m: np.ndarray
    cr_enu_m: np.ndarray
    impossible: int = 0  # pulses dropped because |DToA| exceeded the receivers' distance


def averaged(groups: list[PulseGroup]) -> list[StopData]:
    """Each group's robust DToA (``science.robust``: a skipped Huber M-estimate on a scale pooled over the
    team), the pulses kept and the pooled one-pulse σ carried as each stop's scatter."""
    lost = sum(g.impossible for g in groups if not len(g.pulses))  # groups with no possible pulse
    groups = [g for g in groups if len(g.pulses)]
    rob = robust_stops([g.dtoa_m for g in groups])
    sigma2 = rob.sigma_m**2 if math.isfinite(rob.sigma_m) else 0.0
    by_stop: dict[int, list[int]] = defaultdict(list)
    for i, g in enumerate(groups):
        by_stop[g.stop].append(i)
    out = []
    for k in sorted(by_stop):
        idx = [i for i in by_stop[k] if rob.kept[i].any()]
        if not idx:
            continue
        pulses = tuple(frozenset(np.array(groups[i].pulses)[rob.kept[i]].tolist()) for i in idx)
        dof = sum(max(len(p) - 1, 0) for p in pulses) * rob.dof_factor
        er = np.array([groups[i].er_enu_m for i in idx])
        cr = np.array([groups[i].cr_enu_m for i in idx])
        out.append(
            StopData(
                k,
                tuple(groups[i].explorer for i in idx),
                (er - cr)[:, :2],
                rob.dtoa_m[idx],
                pulses,
                er,
                cr,
                sigma2 * dof,
                dof,
                rejected=sum(int((~rob.kept[i]).sum()) for i in idx),
                impossible=sum(groups[i].impossible for i in idx),
            )
        )
    if lost and out:
        out[0] = replace(out[0], impossible=out[0].impossible + lost)
    return out


def stop_data(team: TeamConfig, reports: Iterable[ToaReport], ref: LatLon | None = None) -> list[StopData]:
    """Pair and average a team's reports per stop (see the module docstring); absolute positions are
    given in East/North/Up at ``ref`` (default: the team's centre). A pulse whose DToA exceeds the two
    receivers' distance (plus 10 σ) is dropped and counted, whichever of its reports came first."""
    cr_name = team.center_vehicle.name
    er_names = [v.name for v in team.explorers]
    c = ref or team.center
    cr: dict[int, ToaReport] = {}
    er: dict[str, dict[int, dict[int, ToaReport]]] = {n: defaultdict(dict) for n in er_names}
    for r in reports:
        if r.team != team.name:
            continue
        if r.vehicle == cr_name and r.role == Role.CENTER.value:
            cr[r.pulse] = r
        elif r.vehicle in er and r.role == Role.EXPLORER.value:
            er[r.vehicle][r.stop][r.pulse] = r
    groups = []
    for k in sorted({k for n in er_names for k in er[n]}):
        for n in er_names:
            got = er[n].get(k, {})
            both = sorted(p for p in got if p in cr)
            if not both:
                continue
            lat = [got[p].lat_deg for p in both] + [cr[p].lat_deg for p in both]
            lon = [got[p].lon_deg for p in both] + [cr[p].lon_deg for p in both]
            alt = [got[p].alt_m for p in both] + [cr[p].alt_m for p in both]
            e, nn, u = geodetic_to_enu(lat, lon, alt, c.lat_deg, c.lon_deg)
            m = len(both)
            er_pos = np.column_stack([e[:m], nn[:m], u[:m]])
            cr_pos = np.column_stack([e[m:], nn[m:], u[m:]])
            per_pulse = np.array([(cr[p].toa_ps - got[p].toa_ps) * C_M_PER_PS for p in both])
            reach = np.linalg.norm(er_pos - cr_pos, axis=1) + IMPOSSIBLE_SIGMAS * team.dtoa_sigma_m
            ok = np.abs(per_pulse) <= reach
            if not ok.any():
                groups.append(PulseGroup(k, n, (), np.zeros(0), np.zeros(3), np.zeros(3), int(m)))
                continue
            groups.append(
                PulseGroup(
                    k,
                    n,
                    tuple(int(p) for p in np.array(both)[ok]),
                    per_pulse[ok],
                    er_pos[ok].mean(axis=0),
                    cr_pos[ok].mean(axis=0),
                    int((~ok).sum()),
                )
            )
    return averaged(groups)


def stacked(team: TeamConfig, data: list[StopData]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions (N, 2), DToAs (N,), covariance (N, N)) of every stop's averaged DToAs."""
    return _stacked(team, data)


def _stacked(team: TeamConfig, data: list[StopData]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    noise = ToaNoise.matching(team.dtoa_sigma_m)
    g2 = team.gnss_sigma_m**2
    se2, sc2 = noise.explorer_sigma_m**2 + g2, noise.center_sigma_m**2 + g2
    P = np.concatenate([d.positions_m for d in data])
    y = np.concatenate([d.dtoa_m for d in data])
    names = np.array([n for d in data for n in d.explorers])
    b2 = team.clock_offset_sigma_m**2
    C = b2 * (1.0 + (names[:, None] == names[None, :]))
    i = 0
    for d in data:
        for a, pa in enumerate(d.pulses):
            for b, pb in enumerate(d.pulses):
                C[i + a, i + b] += (
                    (se2 + sc2) / len(pa) if a == b else sc2 * len(pa & pb) / (len(pa) * len(pb))
                ) + _timing_m2(team, pa, pb, a == b)
        i += len(d.pulses)
    return P, y, C


def _timing_m2(team: TeamConfig, pa: frozenset[int], pb: frozenset[int], same: bool) -> float:
    """The time transfer's share of two averaged DToAs of one stop (``science.timing``): an explorer's
    own and its CR's over its pulses, 2τ²(P); two explorers share the CR's over the pulses both heard."""
    if not team.timing_sigma_ns:
        return 0.0
    period = team.pulse_period_s
    if same:
        return 2.0 * stop_timing_var_m2(len(pa), period, team.timing_sigma_ns)
    shared = len(pa & pb)
    if not shared:
        return 0.0
    # the CR's mean over the shared pulses, weighted into each explorer's mean (shared/P_a · shared/P_b)
    return stop_timing_var_m2(shared, period, team.timing_sigma_ns) * shared**2 / (len(pa) * len(pb))


def estimate_team(
    team: TeamConfig, reports: Iterable[ToaReport], planned_stops: int | None = None
) -> TeamEstimate:
    """The team's estimate from every report so far."""
    return estimate_stops(team, stop_data(team, reports), planned_stops)


def _effective_dof(data: list[StopData]) -> float:
    """Degrees of freedom of the scatter as a scaled χ² (Satterthwaite): the explorers of a stop share
    the CR's error of each pulse, so their scatters correlate (ρ² = ¼ between two) and M of them weigh
    as M / (1 + (M − 1)/4) independent ones."""
    return sum(d.scatter_dof / (1.0 + (len(d.explorers) - 1) / 4.0) for d in data)


def _honest_noise(team: TeamConfig, data: list[StopData], warnings: list[str]) -> tuple[TeamConfig, float]:
    """The team with the one-pulse noise its data show (σ̂ from the pulses' scatter, which does not depend
    on the bearing) and ν′, that estimate's degrees of freedom; the planned noise and ν′ = ∞ when the
    stops have fewer than two pulses' scatter. Says so when σ̂ rejects the planned σ at 1 %."""
    dof = sum(d.scatter_dof for d in data)
    nu = _effective_dof(data)
    if dof < 2:
        return team, math.inf
    ratio = sum(d.scatter_m2 for d in data) / dof / team.dtoa_sigma_m**2
    if team.timing_sigma_ns:  # what the time transfer adds to the scatter is not the pulses' noise
        timing = _timing_scatter_m2(team, data) / dof / team.dtoa_sigma_m**2
        ratio = max(ratio - timing, MIN_NOISE_RATIO)
    if ratio > _noise_test_level(nu):
        warnings.append(
            f"the pulses scatter {math.sqrt(ratio) * team.dtoa_sigma_m * 100:.1f} cm, more than the "
            f"planned dtoa_sigma_m {team.dtoa_sigma_m * 100:.1f} cm: the interval uses the measured noise"
        )
    return replace(team, dtoa_sigma_m=max(math.sqrt(ratio) * team.dtoa_sigma_m, 1e-6)), nu


def _timing_scatter_m2(team: TeamConfig, data: list[StopData]) -> float:
    """What the time transfer adds to the stops' scatter (``science.timing.scatter_factor``): each
    explorer's pulses carry its own and its CR's mapping errors."""
    if not team.timing_sigma_ns:
        return 0.0
    e2 = edge_var_m2(team.timing_sigma_ns)
    return sum(
        2.0 * e2 * (len(p) - 1) * scatter_factor(len(p), team.pulse_period_s) for d in data for p in d.pulses
    )


def _with_known_parts(
    team: TeamConfig, data: list[StopData], C_all: np.ndarray, phi: float, std: float, nu: float
) -> float:
    """The degrees of freedom of the bearing's whole variance when only its ToA part is estimated
    (GNSS and clock errors come from the scenario, not from the scatter): Satterthwaite,
    ν·(V / V_ToA)², V_ToA the variance the ToA noise alone would give (``C_all``: the full covariance)."""
    if not math.isfinite(nu) or not (team.gnss_sigma_m or team.clock_offset_sigma_m or team.timing_sigma_ns):
        return nu
    P, _, C = _stacked(replace(team, gnss_sigma_m=0.0, clock_offset_sigma_m=0.0, timing_sigma_ns=0.0), data)
    u = np.array([-math.sin(phi), math.cos(phi)])
    # the ToA part of the bearing's variance: its sandwich with the ToA covariance alone
    g = np.linalg.solve(C_all, P @ u)
    v_toa = float(g @ C @ g) / float((P @ u) @ g) ** 2
    if not v_toa > 0:
        return nu
    return nu * (std**2 / v_toa) ** 2


@functools.lru_cache(maxsize=4096)
def interval_level(nu: float, dims: int) -> float:
    """Δχ² of a 95 % region in ``dims`` parameters: χ²_dims(0.95) with a known noise, dims·F(dims, ν)(0.95)
    when the noise is estimated with ν degrees of freedom (t² for one parameter)."""
    if not math.isfinite(nu):
        return float(stats.chi2.ppf(0.95, dims))
    return dims * float(stats.f.ppf(0.95, dims, nu))


@functools.lru_cache(maxsize=4096)
def _noise_test_level(nu: float) -> float:
    """χ²_ν(1 − NOISE_TEST_P) / ν: the scatter ratio above which the planned noise is rejected."""
    return float(stats.chi2.ppf(1.0 - NOISE_TEST_P, nu)) / nu


def _rejections(data: list[StopData]) -> list[str]:
    """Say every pulse left out: outliers of the robust estimate, DToAs no geometry allows."""
    out, total = [], sum(len(p) for d in data for p in d.pulses)
    rejected, impossible = sum(d.rejected for d in data), sum(d.impossible for d in data)
    if rejected:
        out.append(
            f"{rejected} of {total + rejected} pulses rejected as outliers (late, non-line-of-sight arrivals?)"
        )
    if impossible:
        out.append(f"{impossible} pulses dropped: their DToA exceeds the distance between the two receivers")
    return out


def _span_text(span: RangeSpan) -> str:
    def m(x: float) -> str:
        return f"{x / 1000:g} km" if x >= 1000 else f"{x:.0f} m"

    return f"{m(span.range_min_m)}–{m(span.range_max_m)}"


def estimate_stops(team: TeamConfig, data: list[StopData], planned_stops: int | None = None) -> TeamEstimate:
    """The team's estimate from its averaged stops (:func:`stop_data`, or a synthetic equivalent).

    One rule for the interval: the noise the data show (:func:`_honest_noise`) with its degrees of
    freedom; the plane wave where its bias over the scenario's range span is below
    ``PLANE_WAVE_BIAS_MAX`` σ, else the spherical model with the range as a nuisance
    (``science.nearfield``). The bearing printed is the interval's centre, σ its half-width / 1.96.
    """
    K = planned_stops if planned_stops is not None else (team.stops or 0)
    used = tuple(d.stop for d in data)
    missing = tuple(k for k in range(K) if k not in used)
    if not data:
        return TeamEstimate(team.name, EstimateStatus.NO_DATA, missing_stops=missing)
    warnings: list[str] = []
    honest, nu = _honest_noise(team, data, warnings)
    P, y, C = _stacked(honest, data)
    est = mle_design(P, y, C)
    phi, std = float(est.phi_rad), float(est.std_rad)
    nu = _with_known_parts(honest, data, C, phi, std, nu)
    amb, mirror = _ambiguity(P, y, C, phi, bool(np.asarray(est.ambiguous)))
    if amb:
        warnings.append(_ambiguity_text(team, data, phi, mirror))
    if missing and planned_stops is not None and len(used) < K:
        warnings.append(f"no data yet for stop(s) {', '.join(str(k + 1) for k in missing)}")
    warnings.extend(_rejections(data))
    pulses = sum(len(p) for d in data for p in d.pulses)
    if not (math.isfinite(phi) and math.isfinite(std)):
        # one stop of one explorer fixes no bearing: say there is none rather than print a NaN or an ∞
        return TeamEstimate(
            team.name,
            EstimateStatus.NO_DATA,
            missing_stops=missing,
            warnings=(*warnings, "not enough stops yet to fix a bearing"),
        )
    half = math.sqrt(interval_level(nu, 1)) * std
    name = "ml"
    er = np.concatenate([d.er_enu_m for d in data])
    cr = np.concatenate([d.cr_enu_m for d in data])
    span = team.range_span
    if plane_wave_bias_rad(er, cr, C, phi, span) >= PLANE_WAVE_BIAS_MAX * std:
        q = interval_level(nu, 2)
        pb = profile_bearing(er, cr, y, C, phi, span, q)
        phi, half, name = pb.centre_rad, pb.half_rad, "ml+range-profile"
        if amb and math.isfinite(mirror):
            mirror = profile_bearing(er, cr, y, C, mirror, span, q).centre_rad
        if pb.half_rad > RANGE_WIDENS * pb.conditional_half_rad:
            warnings.append(
                f"range {_span_text(span)} unknown: ±{math.degrees(half):.1f}° "
                f"(±{math.degrees(pb.conditional_half_rad):.1f}° were the range known)"
            )
    return TeamEstimate(
        team.name,
        EstimateStatus.ESTIMATE,
        float(math.remainder(phi, 2 * math.pi)),
        half / Z95,
        used,
        pulses,
        missing,
        amb,
        name,
        tuple(warnings),
        mirror if amb else math.nan,
        honest.dtoa_sigma_m,
        nu,
    )


def _ambiguity(
    P: np.ndarray,
    y: np.ndarray,
    C: np.ndarray,
    phi_rad: float,
    hard_case: bool,
) -> tuple[bool, float]:
    """Whether the geometry flown can tell the bearing from its mirror: the cost's other local minimum
    (``mirror_candidate``) fits within ``AMBIGUITY_DCHI2`` of the best. Returns (ambiguous, its φ)."""
    if not (math.isfinite(phi_rad) and len(y) >= 1):
        return hard_case, math.nan
    cand = mirror_candidate(P, y, C, phi_rad)
    if cand is None:
        return hard_case, math.nan
    phi2, dchi2 = cand
    return hard_case or dchi2 < AMBIGUITY_DCHI2, phi2


def _ambiguity_text(team: TeamConfig, data: list[StopData], phi_rad: float, mirror_rad: float) -> str:
    """The warning of an ambiguous bearing: both candidates, and why (the explorers that sent nothing)."""
    heard = {n for d in data for n in d.explorers}
    silent = [v.name for v in team.explorers if v.name not in heard]
    why = (
        f"no reports from {', '.join(silent)}: the stops left are collinear with the CR"
        if silent
        else "the stops so far are (nearly) collinear with the CR"
    )
    both = f"{float(phi_rad_to_bearing_deg(phi_rad)):.1f}°"
    if math.isfinite(mirror_rad):
        both += f" or its mirror {float(phi_rad_to_bearing_deg(mirror_rad)):.1f}°"
    return f"AMBIGUOUS: {both}; {why}; the data cannot tell them apart"
