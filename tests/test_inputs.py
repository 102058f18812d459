"""Bad input: every science entry point names the parameter it rejects."""

from __future__ import annotations

import math

import pytest

from aoa_rescue.science import design as D
from aoa_rescue.science.formation import Formation, drf, isotropic, pair, trf
from aoa_rescue.science.measurement import DtoaNoise, ToaNoise
from aoa_rescue.science.montecarlo import evaluate

BAD_LENGTHS = [0.0, -1.0, math.nan, math.inf, -math.inf]


@pytest.mark.parametrize("value", BAD_LENGTHS)
def test_bad_lengths_name_the_parameter(value: float) -> None:
    with pytest.raises(ValueError, match="radius_m"):
        drf(value, 10.0, 3)
    with pytest.raises(ValueError, match="step_m"):
        trf(10.0, value, 3)
    with pytest.raises(ValueError, match="dtoa_sigma_m"):
        DtoaNoise(value)
    with pytest.raises(ValueError, match="explorer_sigma_m"):
        ToaNoise(value, 0.1)
    with pytest.raises(ValueError, match="radius_m"):
        pair(value, 1.0)


@pytest.mark.parametrize("stops", [0, -3, 1.5, True])
def test_bad_stop_counts(stops: int) -> None:
    with pytest.raises(ValueError, match="stops"):
        drf(10.0, 10.0, stops)
    with pytest.raises(ValueError, match="stops"):
        isotropic(10.0, 10.0, stops, 3)


@pytest.mark.parametrize("psi_deg", [-90.001, 90.5, 180.0])
def test_psi_outside_plus_minus_90_degrees(psi_deg: float) -> None:
    with pytest.raises(ValueError, match="psi_rad"):
        drf(10.0, 10.0, 4, math.radians(psi_deg))


def test_psi_vector_shape_and_nan() -> None:
    with pytest.raises(ValueError, match="K − 1"):
        drf(10.0, 10.0, 4, [0.1, 0.2])
    with pytest.raises(ValueError, match="psi_rad"):
        drf(10.0, 10.0, 3, math.nan)
    assert drf(10.0, 10.0, 1).stops == 1  # one stop: no step, an empty Ψ


def test_formation_shape_and_immutability() -> None:
    with pytest.raises(ValueError, match="shape"):
        Formation([[1.0, 2.0]])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="finite"):
        Formation([[[math.nan, 0.0]]])  # type: ignore[arg-type]
    f = trf(10.0, 10.0, 2)
    with pytest.raises(ValueError, match="read-only"):
        f.stops_m[0, 0, 0] = 1.0


def test_inputs_are_never_mutated() -> None:
    import numpy as np

    psi = np.array([0.1, 0.2, 0.3])
    before = psi.copy()
    drf(10.0, 10.0, 4, psi)
    assert np.array_equal(psi, before)


def test_monte_carlo_and_design_arguments() -> None:
    f = drf(10.0, 10.0, 3)
    n = DtoaNoise(0.5)
    with pytest.raises(ValueError, match="trials"):
        evaluate(f, n, trials=0, rng=1)
    with pytest.raises(ValueError, match="phi0_rad"):
        evaluate(f, n, trials=10, rng=1, phi0_rad=math.nan)
    with pytest.raises(ValueError, match="target_std_deg"):
        D.smallest_k("drf", 10.0, 10.0, n, -1.0, seed=1)
    with pytest.raises(ValueError, match="formation"):
        D.smallest_k("ring", 10.0, 10.0, n, 1.0, seed=1)
    with pytest.raises(ValueError, match="stops"):
        D.op1(10.0, 10.0, 1, n, seed=1)
