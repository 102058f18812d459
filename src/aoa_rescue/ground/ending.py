"""The end of a flight: every vehicle landed, then every report the vehicles say they made collected (or
a bound reached), fused and recorded."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Mapping

from aoa_rescue.bus.collector import Collector
from aoa_rescue.fusion.operation import OperationEstimate
from aoa_rescue.ground.fleet import Fleet
from aoa_rescue.ground.vehicles import VehicleState
from aoa_rescue.link.commands import MissionState
from aoa_rescue.link.errors import LinkError

__all__ = ["QUIET_S", "all_landed", "drain", "landing_report", "wait_landed"]

QUIET_S = 1.0  # the end of an operation: no report nor status for this long means none is on its way


def all_landed(vehicles: Mapping[str, VehicleState]) -> bool:
    """Every vehicle reports its mission complete and has landed and disarmed (ArduCopter stays in AUTO
    after landing; the mission state and the disarm say it is over)."""
    return all(v.landed() for v in vehicles.values())


def landing_report(vehicles: Mapping[str, VehicleState]) -> list[tuple[str, bool, str]]:
    """Per vehicle: label, landed and complete, and what it last reported."""
    out = []
    for v in vehicles.values():
        known = v.mission_state in {int(m) for m in MissionState}
        state = MissionState(v.mission_state).name.lower() if known else "?"
        alt = "?" if v.alt_m is None else f"{v.alt_m:.1f} m"
        text = f"{'disarmed' if not v.armed else 'ARMED'}, altitude {alt}, mission {state}, mode {v.mode}"
        out.append((v.label, v.landed(), text))
    return out


async def wait_landed(
    vehicles: Mapping[str, VehicleState],
    check: Callable[[], None],
    timeout_s: float,
    clock: Callable[[], float] | None = None,
    wall_bound_s: float | None = None,
) -> None:
    """Until every vehicle has landed (``check`` raising if the service failed; LinkError after
    ``timeout_s`` of ``clock`` (default: the loop's), or ``wall_bound_s`` of the loop's clock whatever
    ``clock`` does, naming the vehicles still out)."""
    loop = asyncio.get_running_loop()
    now = clock or loop.time
    deadline, wall_deadline = now() + timeout_s, loop.time() + (wall_bound_s or timeout_s)
    while not all_landed(vehicles):
        check()
        if now() > deadline or loop.time() > wall_deadline:
            late = [v.label for v in vehicles.values() if not v.landed()]
            waited = f"{timeout_s:.0f} s" + ("" if clock is None else " of the fleet's clock")
            raise LinkError(f"missions not complete after {waited}: {', '.join(late)}")
        await asyncio.sleep(0.05)


async def drain(
    collector: Collector, fleet: Fleet, check: Callable[[], None], timeout_s: float
) -> OperationEstimate:
    """Wait (bounded) until the collector has every report the vehicles say they made and the bus has been
    quiet for ``QUIET_S`` (a count still on its way would otherwise look complete), asking the agents for
    what is missing; then fuse and record."""
    c = collector
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    await fleet.flush(timeout_s)

    def waiting() -> bool:
        quiet = time.monotonic() - c.last_message_s >= QUIET_S
        return not quiet or any(g.missing for g in c.gaps())

    asked = -1.0
    while waiting() and loop.time() < deadline:
        check()
        if loop.time() - asked >= 1.0:  # onboard agents send again what the ground misses
            await c.request_resend([g for g in c.gaps() if g.missing])
            asked = loop.time()
        await asyncio.sleep(0.05)
    check()
    est = c.fuse_now()
    c.record(est)
    return est
