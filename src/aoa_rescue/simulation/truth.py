"""A simulation knows where the transmitter is: each team's true bearing and the fix's distance from the
truth, added to an operation's result (the ground service never sees them)."""

from __future__ import annotations

import math
from dataclasses import replace

from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.ground.run import OperationResult
from aoa_rescue.plan.scenario import Scenario

__all__ = ["with_truth"]


def with_truth(result: OperationResult, scenario: Scenario) -> OperationResult:
    """``result`` with the true bearing per team and the fix's error in metres (the scenario's emitter)."""
    em = scenario.simulation.emitter
    if em is None:
        return result
    truth = {}
    for t in scenario.teams:
        e, n, _ = geodetic_to_enu(em.lat_deg, em.lon_deg, 0.0, t.center.lat_deg, t.center.lon_deg)
        truth[t.name] = math.degrees(math.atan2(float(e), float(n))) % 360.0
    ref = scenario.teams[0].center
    e, n, _ = geodetic_to_enu(em.lat_deg, em.lon_deg, 0.0, ref.lat_deg, ref.lon_deg)
    fix = result.estimate.fix if result.estimate is not None else None
    err = None if fix is None else math.hypot(fix.east_m - float(e), fix.north_m - float(n))
    return replace(result, truth_bearing_deg=truth, fix_error_m=err)
