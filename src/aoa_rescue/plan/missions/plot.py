"""A PNG of one team's plan in local East/North metres around the CR: stops numbered, predicted accuracy."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from aoa_rescue.plan.planning import TeamPlan

__all__ = ["plot_team"]


def plot_team(path: Path, plan: TeamPlan, emitter_en_m: tuple[float, float] | None = None) -> None:
    """Draw each explorer's stops (numbered 1…K) and legs, the CR, and the emitter's direction if known."""
    team = plan.team
    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=110)
    ax.plot([0.0], [0.0], "k^", ms=10, label=f"{team.center_vehicle.name} (CR)")
    for m, er in enumerate(team.explorers):
        pts = plan.stops_en_m[:, m, :]
        (line,) = ax.plot(pts[:, 0], pts[:, 1], "o-", ms=5, lw=1.2, label=er.name)
        for k, (e, n) in enumerate(pts):
            ax.annotate(
                str(k + 1),
                (e, n),
                textcoords="offset points",
                xytext=(4, 4),
                fontsize=8,
                color=line.get_color(),
            )
    if emitter_en_m is not None:
        e, n = emitter_en_m
        scale = 0.9 * float(abs(plan.stops_en_m).max()) / max(math.hypot(e, n), 1e-9)
        ax.plot([0.0, e * scale], [0.0, n * scale], "r--", lw=1.0, label="towards the emitter (simulated)")
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("East (m)")
    ax.set_ylabel("North (m)")
    ax.set_title(
        f"team {team.name}: {team.resolved_formation.value.upper()}, K = {plan.stops}, "
        f"predicted σ = {plan.predicted_std_deg:.2f}° ({plan.pulses_per_stop} pulses per stop)",
        fontsize=10,
    )
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
