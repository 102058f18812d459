"""Scenario → plan: each team's designed trajectory in local East-North around its CR, with accuracy.

Design choices: the DRF uses the CRLB designer with its mirror guard (deterministic and fast, and within
about 1° and 1 % of the paper's Monte-Carlo OP-1, see docs/reproduction.md); the TRF flies the
opposed design (two explorers opposite each other, the axis turning 90° a stop: its bearing stays honest
near the emitter, where the paper's quadrature formation with radial steps, kept for K = 1, is biased); three or more explorers use the isotropic design. Every design is
checked by a seeded Monte Carlo of the exact ML estimator for an unknown (uniform) bearing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from aoa_rescue.errors import PlanError
from aoa_rescue.plan.scenario import FormationKind, Scenario, TeamConfig
from aoa_rescue.science import design
from aoa_rescue.science.design import DesignResult
from aoa_rescue.science.formation import Formation, opposed, trf
from aoa_rescue.science.measurement import DtoaNoise, ToaNoise, covariance
from aoa_rescue.science.nearfield import honest_std_rad
from aoa_rescue.science.prediction import predicted_std_by_stop_deg

__all__ = ["ScenarioPlan", "TeamPlan", "plan_scenario", "plan_team", "pulses_per_stop"]

TRIALS = 100_000
K_MAX = 40


@dataclass(frozen=True)
class TeamPlan:
    """One team's plan: stops of each explorer in local East/North metres around the CR, and accuracy.

    Attributes:
        team: the team's configuration.
        design: the science result (formation in the science frame, CRLB, Monte-Carlo check).
        stops_en_m: ``(K, n_explorers, 2)`` East/North of each explorer's stops, rotated so that ER1's
            first stop lies at ``team.start_bearing_deg`` from the CR.
        pulses_per_stop: pulses expected at each stop, ⌊hover_s / pulse period⌋ (at least 1).
    """

    team: TeamConfig
    design: DesignResult
    stops_en_m: NDArray[np.float64]
    pulses_per_stop: int = 1

    @property
    def stops(self) -> int:
        """K."""
        return int(self.stops_en_m.shape[0])

    @property
    def predicted_std_deg(self) -> float:
        """The one predicted σ (``science.prediction``) after all K stops, degrees: the fusion's noise model
        (GNSS and clock errors included) with ``pulses_per_stop`` pulses averaged at each stop."""
        return self.std_by_stop_deg()[-1]

    def std_by_stop_deg(self, pulses: Sequence[int] | None = None) -> list[float]:
        """The predicted σ after the first k stops, k = 1…K; ``pulses``: those heard per stop so far (the
        stops after them count ``pulses_per_stop``)."""
        per = list(pulses or [])[: self.stops]
        per += [self.pulses_per_stop] * (self.stops - len(per))
        t = self.team
        return predicted_std_by_stop_deg(
            self.stops_en_m, per, t.dtoa_sigma_m, t.gnss_sigma_m, t.clock_offset_sigma_m,
            t.timing_sigma_ns, t.pulse_period_s,
        )  # fmt: skip

    @property
    def monte_carlo_std_deg(self) -> float:
        """The design's Monte-Carlo check: σ of the exact ML for one pulse per stop, no GNSS or clock error."""
        return self.design.monte_carlo.std_deg


@dataclass(frozen=True)
class ScenarioPlan:
    """The plans of every team of a scenario."""

    scenario: Scenario
    teams: tuple[TeamPlan, ...]


def _rotate(stops: NDArray[np.float64], bearing_deg: float) -> NDArray[np.float64]:
    """The science frame puts ER1's first stop at θ = 0 (East); turn it to the bearing asked for."""
    a = math.radians(90.0 - bearing_deg)
    c, s = math.cos(a), math.sin(a)
    return np.asarray(stops @ np.array([[c, s], [-s, c]]))


def _design_at(team: TeamConfig, kind: FormationKind, stops: int, seed: int) -> DesignResult:
    noise = DtoaNoise(team.dtoa_sigma_m)
    if kind is FormationKind.DRF:
        return design.crlb_design(team.radius_m, team.step_m, stops, noise, seed=seed, trials=TRIALS)
    if kind is FormationKind.TRF:
        if stops >= 2 and _opposed_is_better(team, stops):
            return design.opposed_design(team.radius_m, team.step_m, stops, noise, seed=seed, trials=TRIALS)
        return design.trf_design(team.radius_m, team.step_m, stops, noise, seed=seed, trials=TRIALS)
    return design.isotropic_design(
        team.radius_m, team.step_m, stops, len(team.explorers), noise, seed=seed, trials=TRIALS
    )


def _opposed_is_better(team: TeamConfig, stops: int) -> bool:
    """Whether the opposed design's honest σ (the range and the ground's height as nuisances over the
    team's span) beats the paper's quadrature TRF with radial steps at this K (it does for K ≥ 2 at our
    baselines: 1.04–1.14 against 2.7–4.2 times the quadrature's plane-wave CRLB)."""
    noise = ToaNoise.matching(team.dtoa_sigma_m)
    span = team.range_span

    def honest(f: Formation) -> float:
        return honest_std_rad(f.stops_m, covariance(f, noise), span, team.altitude_m)

    return honest(opposed(team.radius_m, team.step_m, stops)) < honest(trf(team.radius_m, team.step_m, stops))


def pulses_per_stop(team: TeamConfig, pulse_period_s: float) -> int:
    """Pulses a hover of ``team.hover_s`` is sure to hear: ⌊hover / period⌋, at least 1."""
    return max(1, int(team.hover_s // pulse_period_s))


def plan_team(team: TeamConfig, seed: int, pulse_period_s: float = 1.0) -> TeamPlan:
    """Design one team: at its K, or at the smallest K whose predicted σ meets its target accuracy."""
    kind = team.resolved_formation
    pulses = pulses_per_stop(team, pulse_period_s)
    if team.stops is not None:
        res = _design_at(team, kind, team.stops, seed)
        return TeamPlan(team, res, _rotate(res.formation.stops_m, team.start_bearing_deg), pulses)
    assert team.target_std_deg is not None
    target = team.target_std_deg
    k_min = 2 if kind is FormationKind.DRF else 1
    for K in range(k_min, K_MAX + 1):
        res = _design_at(team, kind, K, seed)
        tp = TeamPlan(team, res, _rotate(res.formation.stops_m, team.start_bearing_deg), pulses)
        if tp.predicted_std_deg <= target:
            return tp
    raise PlanError(
        f"team {team.name}: no K ≤ {K_MAX} reaches σ ≤ {target:g}° with this radius, step and noise"
    )


def plan_scenario(scenario: Scenario) -> ScenarioPlan:
    """Design every team of the scenario."""
    period = scenario.simulation.pulse_period_s
    return ScenarioPlan(scenario, tuple(plan_team(t, scenario.seed, period) for t in scenario.teams))
