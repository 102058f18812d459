"""A test vehicle fleet as its own process: publishes a team's synthetic reports through real reporters.

``python -m tests.publisher SCENARIO PORT OP ACKED_FILE [--period-s P]``: one reporter per vehicle,
reports submitted at ``period_s`` each; every report the broker acknowledged is appended to ACKED_FILE
as ``vehicle seq`` (flushed at once), then ``done`` when all are acknowledged.
"""

from __future__ import annotations

import argparse
import asyncio
import os

import numpy as np

from aoa_rescue.aio import cancel_and_wait
from aoa_rescue.bus.broker import BrokerAddress
from aoa_rescue.bus.reporter import Reporter
from aoa_rescue.plan.planning import plan_scenario
from aoa_rescue.plan.scenario import load_scenario
from aoa_rescue.report import ToaReport
from aoa_rescue.simulation.synthetic import synthetic_reports


async def main() -> None:
    p = argparse.ArgumentParser()
    for name in ("scenario", "port", "op", "acked"):
        p.add_argument(name)
    p.add_argument("--period-s", type=float, default=0.01)
    a = p.parse_args()
    s = load_scenario(a.scenario)
    tp = plan_scenario(s).teams[0]
    assert s.simulation.emitter is not None
    reports = synthetic_reports(tp.team, tp, s.simulation.emitter, s.simulation, np.random.default_rng(3))
    address = BrokerAddress("127.0.0.1", int(a.port))
    with open(a.acked, "a", buffering=1) as out:

        def acked(r: ToaReport) -> None:
            out.write(f"{r.vehicle} {r.seq}\n")
            out.flush()
            os.fsync(out.fileno())

        reps = {
            v.name: Reporter(address, a.op, tp.team.name, v.name, on_acked=acked) for v in tp.team.vehicles
        }
        tasks = [asyncio.create_task(r.run()) for r in reps.values()]
        for r in reports:
            reps[r.vehicle].submit(r)
            await asyncio.sleep(a.period_s)
        while any(r.pending for r in reps.values()):
            await asyncio.sleep(0.05)
        out.write("done\n")
        await cancel_and_wait([*tasks])


if __name__ == "__main__":
    asyncio.run(main())
