"""Scenario → plan: each team's designed trajectory in local East-North around its CR, with accuracy.

Design choices: the DRF uses the CRLB designer with its mirror guard (deterministic and fast, and within
about 1° and 1 % of the paper's Monte-Carlo OP-1, see docs/reproduction.md); the TRF is the paper's
quadrature formation with radial steps; three or more explorers use the isotropic design. Every design is
checked by a seeded Monte Carlo of the exact ML estimator for an unknown (uniform) bearing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .errors import PlanError
from .scenario import FormationKind, Scenario, TeamConfig
from .science import design
from .science.design import DesignResult
from .science.estimators import crlb_uniform
from .science.formation import Formation
from .science.measurement import DtoaNoise, ToaNoise

__all__ = ["ScenarioPlan", "TeamPlan", "plan_scenario", "plan_team"]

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
    """

    team: TeamConfig
    design: DesignResult
    stops_en_m: NDArray[np.float64]

    @property
    def stops(self) -> int:
        """K."""
        return int(self.stops_en_m.shape[0])

    @property
    def predicted_std_deg(self) -> float:
        """The Monte-Carlo σ of the bearing estimate (unknown bearing), degrees."""
        return self.design.monte_carlo.std_deg

    def std_by_stop_deg(self, pulses_per_stop: int = 1) -> list[float]:
        """√CRLB (uniform bearing) after the first k stops, k = 1…K, with that many pulses averaged per stop."""
        noise = ToaNoise.matching(self.team.dtoa_sigma_m)
        out = []
        for k in range(1, self.stops + 1):
            v = crlb_uniform(Formation(self.stops_en_m[:k]), noise)
            out.append(
                math.degrees(math.sqrt(v)) / math.sqrt(pulses_per_stop) if math.isfinite(v) else math.inf
            )
        return out

    @property
    def crlb_std_deg(self) -> float:
        """√CRLB averaged over the bearing, degrees."""
        return self.design.predicted_std_deg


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
        return design.trf_design(team.radius_m, team.step_m, stops, noise, seed=seed, trials=TRIALS)
    return design.isotropic_design(
        team.radius_m, team.step_m, stops, len(team.explorers), noise, seed=seed, trials=TRIALS
    )


def plan_team(team: TeamConfig, seed: int) -> TeamPlan:
    """Design one team: at its K, or at the smallest K that meets its target accuracy."""
    kind = team.resolved_formation
    res: DesignResult | None = None
    if team.stops is not None:
        res = _design_at(team, kind, team.stops, seed)
    else:
        assert team.target_std_deg is not None
        target = team.target_std_deg
        k_min = 2 if kind is FormationKind.DRF else 1
        for K in range(k_min, K_MAX + 1):
            res = _design_at(team, kind, K, seed)
            if res.monte_carlo.var_deg2 <= target**2:
                break
        else:
            raise PlanError(
                f"team {team.name}: no K ≤ {K_MAX} reaches σ ≤ {target:g}° with this radius, step and noise"
            )
    assert res is not None
    return TeamPlan(team, res, _rotate(res.formation.stops_m, team.start_bearing_deg))


def plan_scenario(scenario: Scenario) -> ScenarioPlan:
    """Design every team of the scenario."""
    return ScenarioPlan(scenario, tuple(plan_team(t, scenario.seed) for t in scenario.teams))
