"""Benchmark: upload + verify a 100-item mission to each of 3 fake vehicles, our client against MAVSDK.

Both clients talk to the same kind of fake vehicles over loopback UDP in the same run (real time), at 0 %
and 20 % loss (the fake drops that fraction of datagrams in each direction). Prints seconds per fleet
upload and the ratio MAVSDK / ours. Last line: ``ours_0_s=… mavsdk_0_s=… ratio_0=… ours_20_s=… …``.
"""

from __future__ import annotations

import asyncio
import math
import os
import socket
import statistics
import sys
import tempfile
import time
from typing import TextIO

from aoa_rescue.link.errors import LinkError
from aoa_rescue.link.mavsdk_backend import MavsdkBackend
from aoa_rescue.link.mission import MissionClient
from aoa_rescue.link.policy import TransferPolicy
from aoa_rescue.link.transport import MavEndpoint
from aoa_rescue.plan.missions.items import Frame, MavCmd, Mission, MissionItem, e7
from aoa_rescue.plan.scenario import Autopilot
from aoa_rescue.simulation.autopilot.fake import FakeVehicle, FakeVehicleConfig

N_ITEMS = 100
REPEATS = 3
POLICY = TransferPolicy(retries=15)  # both loss levels; at 0 % loss nothing is ever resent


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def mission(sysid: int) -> Mission:
    lat, lon = 46.519, 6.5668 + 0.001 * sysid
    items = [
        MissionItem(MavCmd.NAV_TAKEOFF, Frame.GLOBAL_RELATIVE_ALT, 0, 0, 0, math.nan, e7(lat), e7(lon), 30.0)
    ]
    items += [
        MissionItem(
            MavCmd.NAV_WAYPOINT,
            Frame.GLOBAL_RELATIVE_ALT,
            5.0,
            1.0,
            0.0,
            math.nan,
            e7(lat + 1e-5 * k),
            e7(lon),
            30.0,
        )
        for k in range(N_ITEMS - 2)
    ]
    items.append(MissionItem(MavCmd.NAV_RETURN_TO_LAUNCH, Frame.MISSION))
    return Mission("bench", f"v{sysid}", sysid, Autopilot.ARDUPILOT, e7(lat), e7(lon), tuple(items))


async def fleet(loss: float, seed: int, use_mavsdk: bool) -> float:
    missions = [mission(s) for s in (1, 2, 3)]
    ports = [free_port() for _ in missions]
    fakes = [
        FakeVehicle(
            FakeVehicleConfig(
                m.sysid,
                f"udpin:127.0.0.1:{p}",
                m.home_lat_e7 / 1e7,
                m.home_lon_e7 / 1e7,
                loss=loss,
                seed=seed + m.sysid,
                ready_after_s=0.0,
            )
        )
        for m, p in zip(missions, ports, strict=True)
    ]
    for f in fakes:
        await f.__aenter__()
    try:
        if use_mavsdk:
            async with MavsdkBackend() as b:
                for p in ports:
                    await b.connect(f"udpout:127.0.0.1:{p}")
                for m in missions:
                    await b._system(m.sysid, 10.0)
                t0 = time.perf_counter()
                await asyncio.gather(*(b.upload_verified(m) for m in missions))
                return time.perf_counter() - t0
        links = [MavEndpoint(f"udpout:127.0.0.1:{p}") for p in ports]
        for ln in links:
            await ln.open()
        try:
            await asyncio.sleep(0.2)
            t0 = time.perf_counter()
            await asyncio.gather(
                *(MissionClient(ln, POLICY).upload_verified(m) for ln, m in zip(links, missions, strict=True))
            )
            return time.perf_counter() - t0
        finally:
            for ln in links:
                ln.close()
    finally:
        for f in fakes:
            await f.__aexit__(None, None, None)


async def measure(loss: float, use_mavsdk: bool, out: TextIO) -> tuple[float, int]:
    times, failures = [], 0
    for seed in range(REPEATS):
        try:
            times.append(await fleet(loss, seed * 10, use_mavsdk))
        except LinkError as exc:
            failures += 1
            print(
                f"  {'MAVSDK' if use_mavsdk else 'ours'} loss {loss:.0%} seed {seed}: FAILED: {exc}", file=out
            )
    return (statistics.median(times) if times else math.nan), failures


def _said(name: str, seconds: float, failed: int) -> str:
    """``ours 1.23 s`` (and its failures), or ``MAVSDK failed every try (3 of 3)``: never ``nan s``."""
    if not math.isfinite(seconds):
        return f"{name} failed every try ({failed} of {REPEATS})"
    return f"{name} {seconds:.2f} s" + (f" ({failed} of {REPEATS} failed)" if failed else "")


async def main(out: TextIO) -> None:
    fields = []
    for loss in (0.0, 0.2):
        ours, f_ours = await measure(loss, False, out)
        theirs, f_theirs = await measure(loss, True, out)
        ratio = theirs / ours if math.isfinite(theirs) and math.isfinite(ours) else math.nan
        versus = f"MAVSDK/ours = {ratio:.2f}" if math.isfinite(ratio) else "no ratio"
        print(
            f"loss {loss:.0%}: {_said('ours', ours, f_ours)}, {_said('MAVSDK', theirs, f_theirs)}; {versus}"
            f"  [3 vehicles × {N_ITEMS} items, upload + verify]",
            file=out,
        )
        tag = int(loss * 100)
        fields += [f"ours_{tag}_s={ours:.3f}", f"mavsdk_{tag}_s={theirs:.3f}", f"ratio_{tag}={ratio:.2f}"]
    print(" ".join(fields), file=out)


if __name__ == "__main__":
    # MAVSDK (in-process C++) logs to the process's stdout and stderr: into a file, not between our lines
    results = os.fdopen(os.dup(1), "w", buffering=1)
    with tempfile.NamedTemporaryFile("w", prefix="mavsdk-", suffix=".log", delete=False) as log:
        sys.stdout.flush()
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        asyncio.run(main(results))
    print(f"(MAVSDK's own log: {log.name})", file=results)
