"""The adaptive operation on the synthetic path: honest intervals under optional stopping (coverage in the
binomial band of n = 2000 seeded operations, α = 0.1 % two-sided), termination, extension, the study."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from aoa_rescue.science import design
from aoa_rescue.science.adaptive import AdaptiveConfig, simulate_operations
from aoa_rescue.science.measurement import DtoaNoise
from aoa_rescue.studies.adaptive import _legs, _static_stops

N = 2000
LO, HI = (float(x) / N for x in stats.binom.ppf([0.0005, 0.9995], N, 0.95))


def _cfg(kind: str, planned: float, factor: float, target: float, adaptive: bool) -> AdaptiveConfig:
    X = _static_stops(kind, planned, target)
    return AdaptiveConfig(
        X,
        10.7,
        10.7,
        planned,
        planned * factor,
        5,
        target,
        5.0,
        adaptive=adaptive,
        initial=2 if kind == "drf" else 1,
    )


@pytest.mark.parametrize(("kind", "factor"), [("drf", 0.5), ("drf", 2.0), ("trf", 1.0)])
def test_the_final_interval_covers_despite_stopping_on_the_data(kind: str, factor: float) -> None:
    r = simulate_operations(_cfg(kind, 0.538, factor, 0.5, True), N, np.random.default_rng(7), _legs())
    assert LO <= r.covered.mean() <= HI, (r.covered.mean(), LO, HI)
    assert r.met.all()  # it flies on until the target is met (within the endurance bound)


@pytest.mark.slow
def test_termination_saves_stops_at_low_noise_and_extends_at_high_noise() -> None:
    legs = _legs()
    static = simulate_operations(_cfg("drf", 1.076, 1.0, 0.5, False), N, np.random.default_rng(8), legs)
    assert (static.stops == 8).all() and 0.6 < static.met.mean() < 0.85  # at its threshold: σ̂ scatters
    low = simulate_operations(_cfg("drf", 1.076, 0.5, 0.5, True), N, np.random.default_rng(8), legs)
    high = simulate_operations(_cfg("drf", 1.076, 2.0, 0.5, True), N, np.random.default_rng(8), legs)
    assert low.stops.mean() < 4 < 6 < high.stops.mean() and low.flight_s.mean() < static.flight_s.mean()
    # the rule never stops on fewer than 12 degrees of freedom: 3 DRF stops of 4 each
    assert low.stops.min() >= 3
    again = simulate_operations(_cfg("drf", 1.076, 0.5, 0.5, True), N, np.random.default_rng(8), legs)
    assert np.array_equal(again.phi_rad, low.phi_rad)  # seeded: the same operations


def test_without_the_t_quantile_the_interval_would_undercover() -> None:
    """The band has power: the same adaptive operations judged with ±1.96 σ̂ undercover."""
    r = simulate_operations(_cfg("trf", 0.538, 1.0, 0.5, True), N, np.random.default_rng(9), _legs())
    naive = np.abs(r.error_deg) <= 1.959964 * r.std_deg
    assert naive.mean() < LO < r.covered.mean()


def test_a_designed_drf_is_not_ambiguous_after_its_initial_stops() -> None:
    X = design.crlb_design(10.7, 10.7, 5, DtoaNoise(0.538), seed=1, trials=200).formation.stops_m
    cfg = AdaptiveConfig(X, 10.7, 10.7, 0.538, 0.538, 5, 0.3, 5.0)
    r = simulate_operations(cfg, 500, np.random.default_rng(3), _legs())
    assert np.percentile(np.abs(r.error_deg), 99.9) < 5.0  # no mirror solutions at the end


@pytest.mark.slow
def test_the_study_command_writes_its_table(tmp_path: Path) -> None:
    p = subprocess.run(
        [sys.executable, "-m", "aoa_rescue.cli", "study", "adaptive", "--out", str(tmp_path), "--operations", "100"],
        capture_output=True, text=True, timeout=170, env={"MPLBACKEND": "Agg", **__import__("os").environ},
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    assert "study: 36/36" in p.stdout and "flight time saved" in p.stdout
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert doc["operations_per_configuration"] == 100 and len(doc["savings"]) == 12
    assert (tmp_path / "adaptive.png").stat().st_size > 10_000
    assert len((tmp_path / "adaptive.csv").read_text().splitlines()) == 1 + 108  # static, sure, adaptive
    rows = [line for line in p.stdout.splitlines() if line.startswith((" DRF", " TRF", " form"))]
    assert len(rows) == 37 and max(len(line) for line in rows) <= 80, rows  # the table fits 80 columns
    assert doc["coverage_in_band"]["of"] == 36 and "does_not_pay" in doc
    bad = subprocess.run(
        [sys.executable, "-m", "aoa_rescue.cli", "study", "adaptive", "--out", str(tmp_path), "--operations", "5"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2 and "--operations must be ≥ 100" in bad.stderr


def test_an_ambiguous_bearing_is_re_planned_to_tell_it_from_its_mirror() -> None:
    """Issue 20 §2: after one stop on the East–West line a TRF's bearing (here 40° from East) and its
    mirror (−40°) fit alike. The first designed stop puts the explorers where the two candidates'
    DToAs differ most per second (the North–South line), not where the static design goes next (the same
    line again, in this test); without a known mirror it flies the static design; the stops after it too."""
    import math

    from aoa_rescue.science.adaptive import replan_stops

    here = np.array([[10.7, 0.0], [-10.7, 0.0]])
    radii = np.array([21.4, 32.1])
    collinear = np.array([[[21.4, 0.0], [-21.4, 0.0]], [[32.1, 0.0], [-32.1, 0.0]]])
    phi, mirror = math.radians(40.0), math.radians(-40.0)
    new = replan_stops(phi, 30.0, True, here, radii, collinear, 5.0, _legs(), mirror)
    du = np.array([math.cos(phi) - math.cos(mirror), math.sin(phi) - math.sin(mirror)])
    split = float(np.sum((new[0] @ du) ** 2))
    assert split > 0.9 * float(np.sum((radii[0] * np.array([0.0, 2 * math.sin(phi)])) ** 2))  # ≈ N–S
    assert float(np.sum((collinear[0] @ du) ** 2)) < 1e-9  # the static stop cannot tell them apart
    assert np.allclose(new[1], collinear[1])  # the next re-plan sees the answer first
    blind = replan_stops(phi, 30.0, True, here, radii, collinear, 5.0, _legs())
    assert np.allclose(blind, collinear)
