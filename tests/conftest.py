"""Shared fixtures (the paper's parameters) and the two test tiers: ``make test`` runs every test not marked
``slow`` (at most 5 minutes on an idle 2-core machine, one of each path end to end); ``make test-all`` runs
the ``slow`` ones (the long flights, the 20-kill and 50 k-flood versions, both dialects, third-party peers)."""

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


def pytest_configure(config: pytest.Config) -> None:
    """The ``slow`` marker: the second tier (``make test-all``)."""
    config.addinivalue_line("markers", "slow: the long tier, run by `make test-all` (and by CI)")
