"""``aoa-rescue study adaptive``: the static plan against the adaptive operation, on the fast synthetic path.

For each formation (DRF, TRF), target σ (0.5°, 1°, 2°), planned one-pulse DToA noise (53.8 and 107.6 cm)
and true noise (0.5×, 1×, 2× the planned one): ``operations`` seeded operations toward uniformly drawn
bearings, once flying the static plan (the smallest K whose predicted σ meets the target at the planned
noise, all K flown) and once adaptive (``science.adaptive``: terminate on the honest interval, re-plan
toward the estimate). Both estimate the noise from the data. Flight time is the schedule's: S-curve legs
(``missions.kinematics``) between stops, the hovers, the return, and the take-off climb and landing.
Writes ``adaptive.csv``, ``summary.json`` and ``adaptive.png`` into ``--out``.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from aoa_rescue.plan.missions.kinematics import Kinematics, leg_time_s, leg_time_table
from aoa_rescue.science import design
from aoa_rescue.science.adaptive import AdaptiveConfig, simulate_operations
from aoa_rescue.science.measurement import DtoaNoise
from aoa_rescue.science.prediction import predicted_std_deg

__all__ = ["Row", "run_adaptive_study"]

FORMATIONS = ("drf", "trf")
TARGETS_DEG = (0.5, 1.0, 2.0)
PLANNED_M = (0.538, 1.076)
TRUE_FACTORS = (0.5, 1.0, 2.0)
RADIUS_M = STEP_M = 10.7
HOVER_S = 5.0
PULSES = 5  # a 5 s hover at one pulse per second
ALTITUDE_M = 30.0
ALPHA = 0.001  # two-sided, for the coverage band
MAX_STATIC = 40
ASSURANCE = 0.95  # the assured static plan meets the target in this share of operations …
ASSURANCE_OPERATIONS = 1000  # … of this many, at the largest true noise
METHODS = ("static", "assured", "adaptive")


@dataclass(frozen=True)
class Row:
    """One configuration and method's outcome over its operations."""

    formation: str
    target_deg: float
    planned_m: float
    true_factor: float
    method: str
    operations: int
    stops: float
    flight_s: float
    met: float
    rmse_deg: float
    coverage: float
    band: tuple[float, float]

    @property
    def covered_ok(self) -> bool:
        """Coverage inside its binomial band."""
        return self.band[0] <= self.coverage <= self.band[1]


def _legs() -> Callable[[np.ndarray], np.ndarray]:
    return leg_time_table(Kinematics(5.0, 2.5))


def _designed(kind: str, sigma_m: float, K: int) -> np.ndarray:
    make = design.crlb_design if kind == "drf" else design.trf_design
    return np.asarray(make(RADIUS_M, STEP_M, K, DtoaNoise(sigma_m), seed=1, trials=200).formation.stops_m)


def _static_stops(kind: str, sigma_m: float, target_deg: float) -> np.ndarray:
    """The static plan: the smallest K whose predicted σ (pulses counted) meets the target."""
    for K in range(1 if kind == "trf" else 2, MAX_STATIC + 1):
        X = _designed(kind, sigma_m, K)
        if predicted_std_deg(X, PULSES, sigma_m) <= target_deg:
            return X
    raise ValueError(f"no K ≤ {MAX_STATIC} meets {target_deg}° ({kind}, {sigma_m} m)")


def _assured_stops(
    kind: str,
    sigma_m: float,
    target_deg: float,
    legs: Callable[[np.ndarray], np.ndarray],
    seed: int,
    start: int,
) -> np.ndarray:
    """The static plan a crew sure of its noise only within ``TRUE_FACTORS`` would fly: the smallest K
    whose operations meet the target (by their own honest interval) in at least ``ASSURANCE`` of
    ``ASSURANCE_OPERATIONS`` seeded operations at the largest true noise (and so at every smaller one),
    searched from ``start`` (the planned-noise plan's K)."""
    worst = sigma_m * max(TRUE_FACTORS)
    for K in range(start, MAX_STATIC + 1):
        X = _designed(kind, sigma_m, K)
        cfg = AdaptiveConfig(X, RADIUS_M, STEP_M, sigma_m, worst, PULSES, target_deg, HOVER_S, adaptive=False)
        r = simulate_operations(cfg, ASSURANCE_OPERATIONS, np.random.default_rng([seed, K]), legs)
        if float(r.met.mean()) >= ASSURANCE:
            return X
    raise ValueError(f"no K ≤ {MAX_STATIC} meets {target_deg}° in {ASSURANCE:.0%} ({kind}, {sigma_m} m)")


def _band(n: int) -> tuple[float, float]:
    lo, hi = stats.binom.ppf([ALPHA / 2, 1 - ALPHA / 2], n, 0.95)
    return float(lo) / n, float(hi) / n


def run_adaptive_study(
    out_dir: Path, operations: int, seed: int, progress: Callable[[str], None] | None = None
) -> list[Row]:
    """Every configuration, static and adaptive; writes the files and returns the rows."""
    out_dir.mkdir(parents=True, exist_ok=True)
    legs = _legs()
    overhead = 2.0 * leg_time_s(0.0, ALTITUDE_M, Kinematics(5.0, 2.5))  # climb and descent
    rows: list[Row] = []
    configs = [(f, t, p, x) for f in FORMATIONS for t in TARGETS_DEG for p in PLANNED_M for x in TRUE_FACTORS]
    plans: dict[tuple[str, float, float, str], np.ndarray] = {}
    for i, (kind, target, planned, factor) in enumerate(configs):
        key = (kind, target, planned)
        if (*key, "static") not in plans:
            plans[(*key, "static")] = plans[(*key, "adaptive")] = _static_stops(kind, planned, target)
            start = plans[(*key, "static")].shape[0]
            plans[(*key, "assured")] = _assured_stops(kind, planned, target, legs, seed, start)
        for j, method in enumerate(METHODS):
            cfg = AdaptiveConfig(
                plans[(*key, method)], RADIUS_M, STEP_M, planned, planned * factor, PULSES, target, HOVER_S,
                adaptive=method == "adaptive", initial=2 if kind == "drf" else 1,
            )  # fmt: skip
            rng = np.random.default_rng([seed, i, j])
            r = simulate_operations(cfg, operations, rng, legs)
            rows.append(
                Row(
                    kind, target, planned, factor, method, operations,
                    float(r.stops.mean()), float(r.flight_s.mean() + overhead), float(r.met.mean()),
                    float(np.sqrt(np.mean(r.error_deg**2))), float(r.covered.mean()), _band(operations),
                )
            )  # fmt: skip
        if progress is not None:
            progress(f"{i + 1}/{len(configs)} {kind} target {target}° planned {planned} m × {factor}")
    _write(out_dir, rows)
    return rows


def savings(rows: list[Row], against: str = "assured") -> dict[tuple[str, float, float], float]:
    """Per (formation, target, planned noise): 1 − adaptive/``against`` flight time, averaged over the
    true noises (``assured``: the static plan that meets the target at every one of them)."""
    out = {}
    keys = sorted({(r.formation, r.target_deg, r.planned_m) for r in rows})
    for k in keys:
        mine = [r for r in rows if (r.formation, r.target_deg, r.planned_m) == k]
        s = np.mean([r.flight_s for r in mine if r.method == against])
        a = np.mean([r.flight_s for r in mine if r.method == "adaptive"])
        out[k] = float(1.0 - a / s)
    return out


def summary(rows: list[Row]) -> dict[str, Any]:
    """The headline numbers: savings, target met, coverage in band."""
    sv, naive = savings(rows), savings(rows, "static")
    pairs = [
        (s, a)
        for s in rows
        if s.method == "assured"
        for a in rows
        if a.method == "adaptive"
        and (a.formation, a.target_deg, a.planned_m, a.true_factor)
        == (s.formation, s.target_deg, s.planned_m, s.true_factor)
    ]
    return {
        "operations_per_configuration": rows[0].operations if rows else 0,
        "mean_saving": float(np.mean(list(sv.values()))) if sv else math.nan,
        "savings": {f"{k[0]}-{k[1]}deg-{k[2]}m": round(v, 4) for k, v in sv.items()},
        "does_not_pay": sorted(f"{k[0]}-{k[1]}deg-{k[2]}m" for k, v in sv.items() if v <= 0.0),
        "mean_saving_against_the_planned_noise_plan": float(np.mean(list(naive.values())))
        if naive
        else math.nan,
        "assured_met_at_every_noise": all(s.met >= ASSURANCE - 0.02 for s, _ in pairs),
        "target_met_at_least_as_often": all(a.met >= s.met - 0.02 for s, a in pairs),
        "coverage_in_band": {m: sum(r.covered_ok for r in rows if r.method == m) for m in METHODS}
        | {"of": len(pairs)},
    }


def _write(out_dir: Path, rows: list[Row]) -> None:
    with (out_dir / "adaptive.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(
            ["formation", "target_deg", "planned_m", "true_factor", "method", "operations", "stops",
             "flight_s", "met", "rmse_deg", "coverage", "band_lo", "band_hi"]
        )  # fmt: skip
        for r in rows:
            w.writerow(
                [r.formation, r.target_deg, r.planned_m, r.true_factor, r.method, r.operations,
                 f"{r.stops:.3f}", f"{r.flight_s:.1f}", f"{r.met:.4f}", f"{r.rmse_deg:.4f}",
                 f"{r.coverage:.4f}", f"{r.band[0]:.4f}", f"{r.band[1]:.4f}"]
            )  # fmt: skip
    (out_dir / "summary.json").write_text(json.dumps(summary(rows), indent=1) + "\n", encoding="utf-8")
    _plot(out_dir / "adaptive.png", rows)


def _plot(path: Path, rows: list[Row]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, kind in zip(axes, FORMATIONS, strict=True):
        labels, xs = [], 0
        for target in TARGETS_DEG:
            for planned in PLANNED_M:
                for factor in TRUE_FACTORS:
                    s, q, a = (
                        next(
                            r for r in rows
                            if (r.formation, r.target_deg, r.planned_m, r.true_factor, r.method)
                            == (kind, target, planned, factor, m)
                        )
                        for m in METHODS
                    )  # fmt: skip
                    for dx, r, colour in ((-0.27, s, "#bbb"), (0.0, q, "#555"), (0.27, a, "#1f6fd1")):
                        label = {"static": "static (planned noise)", "assured": "static (95 % at 2×)"}.get(
                            r.method, r.method
                        )
                        ax.bar(xs + dx, r.flight_s, 0.27, color=colour, label=label if xs == 0 else None)
                    if s.met < 0.95:
                        ax.text(
                            xs - 0.27, s.flight_s + 2, f"{s.met:.0%}", ha="center", fontsize=6, rotation=90
                        )
                    labels.append(f"{target:g}°/{planned * 100:.0f}cm/×{factor:g}")
                    xs += 1
        ax.set_xticks(range(len(labels)), labels, rotation=90, fontsize=6)
        ax.set_title(f"{kind.upper()}: flight time (static: % = target met, when below 95 %)", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("mean flight time per operation (s)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
