"""Shared fixtures: the paper's parameters."""

from __future__ import annotations

import pytest

from aoa_rescue.science.measurement import DtoaNoise

L0_M = 10.7
D_M = 10.7
SIGMA_M = 0.538


@pytest.fixture
def paper_noise() -> DtoaNoise:
    """c·σn = 53.8 cm (Fig. 2, Fig. 3a)."""
    return DtoaNoise(SIGMA_M)
