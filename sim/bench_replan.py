"""Benchmark: re-planning one team in flight, against the fake vehicles of each dialect.

For ArduPilot and PX4, runs the single-trf team with ``replan_after_stops = 1`` (4 stops, the
simulation's speed-up) through the ground service and reads from its event log, per re-plan: the design
time (estimate, remaining stops, the scenario's safety check) and the time from the stop's completion to
every explorer's new mission verified. A third run flies ArduPilot at twice the planned noise with a
target (``stop_at_std_deg = 0.25``), so its re-plans design the extension too (up to the geofence's
stops, then the safety check), the slowest design there is. The reference, measured in the same run: the
first upload and verification of the same missions before take-off. The issue's bounds: design < 0.5 s,
verified < 2 s.
Last line: ``design_max_s=… verified_max_s=… first_upload_s=…``.
"""

from __future__ import annotations

import asyncio
import re
import tempfile
import time
from pathlib import Path

from aoa_rescue.ground.service import Ground, prepare_operation
from aoa_rescue.plan.scenario import parse_scenario
from aoa_rescue.simulation.fleet import SimulatedFleet

ROOT = Path(__file__).resolve().parents[1]
LINE = re.compile(r"designed in ([\d.]+) s, uploaded and verified ([\d.]+) s after stop (\d+)")


async def one(autopilot: str, out: Path, extend: bool = False) -> tuple[list[tuple[float, float]], float]:
    import tomllib

    text = (ROOT / "missions" / "single-trf.toml").read_text()
    text, n = re.subn(
        r"(?m)^target_std_deg = [\d.]+$",
        f'stops = 4\nreplan_after_stops = 1\nautopilot = "{autopilot}"',
        text,
    )
    if n != 1:  # the scenario changed under the benchmark: say so, never measure nothing
        raise SystemExit("bench_replan: single-trf.toml has no target_std_deg line to replace")
    # at single-trf's 50× a stop's hover is shorter than an upload: the re-plan would come too late (and is
    # rightly dropped); at 10× it is the demo's pace
    text = text.replace("speedup = 50", "speedup = 10")
    if extend:
        text = text.replace("stops = 4\n", "stops = 3\nstop_at_std_deg = 0.25\n")
        text = text.replace("speedup = 10", "speedup = 10\nnoise_factor = 2")
    s = parse_scenario(tomllib.loads(text), name="bench-replan")
    async with Ground(prepare_operation(s, out), out, fleet=SimulatedFleet(s), fresh=True) as g:
        t0 = time.monotonic()
        await g.upload()
        first = time.monotonic() - t0
        await g.start()
        await g.wait_complete(g.flight_timeout_s())
        got = [(float(m[1]), float(m[2])) for e in g.events if (m := LINE.search(e.text))]
    return got, first


def main() -> None:
    design, verified, firsts = [], [], []
    with tempfile.TemporaryDirectory() as d:
        for ap, extend in (("ardupilot", False), ("px4", False), ("ardupilot", True)):
            got, first = asyncio.run(one(ap, Path(d) / f"{ap}-{extend}", extend))
            firsts.append(first)
            for ds, vs in got:
                design.append(ds)
                verified.append(vs)
            print(
                f"{ap}{' (2× noise: extension)' if extend else ''}: {len(got)} re-plans; design {', '.join(f'{x:.2f}' for x, _ in got)} s; verified "
                f"{', '.join(f'{y:.2f}' for _, y in got)} s after the stop; first upload of the team {first:.2f} s"
            )
    if not verified:
        raise SystemExit("bench_replan: no re-plan happened: nothing measured")
    ratio = max(verified) / max(firsts)
    print(f"re-plan verified / first upload (same missions, same run): {ratio:.2f}")
    print(
        f"design_max_s={max(design):.3f} verified_max_s={max(verified):.3f} first_upload_s={max(firsts):.3f}"
    )


if __name__ == "__main__":
    main()
