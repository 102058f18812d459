"""When a team may stop measuring: the termination rule of ``science.adaptive`` on a team's real stops.

The rule judges the interval the team publishes (``fusion.team.estimate_stops``: the noise the pulses'
scatter shows, its degrees of freedom, the range as a nuisance where the plane wave would be biased):
its half-width ≤ 1.96 × ``target_std_deg``, the mirror resolved, and ν ≥ ``NU_MIN`` pulses' degrees of
freedom. The study (``docs/adaptive.md``) measures that interval's coverage under the rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aoa_rescue.fusion.team import StopData, estimate_stops
from aoa_rescue.plan.scenario import TeamConfig
from aoa_rescue.science.adaptive import NU_MIN, Z95

__all__ = ["Termination", "check_target"]


@dataclass(frozen=True)
class Termination:
    """The rule's verdict after the stops so far, with what it rests on (for the event log)."""

    met: bool
    half_deg: float  # the honest 95 % interval's half-width
    sigma_hat_m: float  # the one-pulse DToA noise the data say
    dof: float  # of σ̂ (fewer than the pulses' for a heavy tail)
    reason: str

    def line(self, team: str, target_deg: float, stops: int) -> str:
        """One line for the event log."""
        return (
            f"{team}: 95 % interval ±{self.half_deg:.2f}° after {stops} stop{'s' if stops != 1 else ''} (noise {self.sigma_hat_m * 100:.1f} cm "
            f"from {self.dof:.0f} degrees of freedom), target ±{Z95 * target_deg:.2f}°: {self.reason}"
        )


def check_target(team: TeamConfig, data: list[StopData], target_deg: float) -> Termination:
    """The termination rule on a team's averaged stops (module docstring): it judges the interval the
    team publishes (``estimate_stops``), nothing narrower."""
    dof = sum(d.scatter_dof for d in data)
    if dof < 1:
        return Termination(False, math.inf, math.nan, dof, "no pulse scatter yet: keep measuring")
    est = estimate_stops(team, data)
    sigma_hat = est.noise_sigma_m
    if est.status.value != "estimate":
        return Termination(False, math.inf, sigma_hat, dof, "no bearing yet: keep measuring")
    half = Z95 * est.std_deg
    if est.ambiguous:
        return Termination(False, half, sigma_hat, dof, "the mirror bearing fits as well: keep measuring")
    if dof < NU_MIN:
        return Termination(
            False, half, sigma_hat, dof, f"fewer than {NU_MIN} degrees of freedom: keep measuring"
        )
    if half <= Z95 * target_deg * (1 + 1e-9) and np.isfinite(half):
        return Termination(True, half, sigma_hat, dof, "target met: measuring ends")
    return Termination(False, half, sigma_hat, dof, "keep measuring")
