"""Benchmark: upload a 100-item mission to each of 3 fake vehicles at once: ours against MAVSDK and MAVProxy.

Every client talks to the same kind of fake ArduPilot (it re-requests an item 1 s after its last request,
as ArduCopter does) over loopback UDP in the same run (real time), at 0, 10, 20 and 30 % loss (the fake
drops that fraction of datagrams in each direction). MAVSDK runs in process (MissionRaw), MAVProxy as
three headless processes (``wp load``, timed from the command to its ``Got MISSION_ACK … ACCEPTED``, after
each has detected its vehicle). Prints the median seconds per fleet upload over three seeds and the ratios
to ours; then ours with the verify (upload + download). Last line: ``ours_0_s=… mavsdk_0_s=… …``.
"""

from __future__ import annotations

import asyncio
import math
import os
import shutil
import socket
import statistics
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TextIO

from aoa_rescue.link.errors import LinkError
from aoa_rescue.link.mavsdk_backend import MavsdkBackend
from aoa_rescue.link.mission import MissionClient
from aoa_rescue.link.policy import TransferPolicy
from aoa_rescue.link.transport import MavEndpoint
from aoa_rescue.plan.missions.formats import write_waypoints
from aoa_rescue.plan.missions.items import Frame, MavCmd, Mission, MissionItem, e7
from aoa_rescue.plan.scenario import Autopilot
from aoa_rescue.simulation.autopilot.fake import FakeVehicle, FakeVehicleConfig

N_ITEMS = 100
REPEATS = 3
LOSSES = (0.0, 0.1, 0.2, 0.3)
POLICY = TransferPolicy(retries=15)  # every loss level; at 0 % loss nothing is ever resent
MAVPROXY = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent))
MAVPROXY_BOUND_S = 90.0  # a MAVProxy upload that has not finished by then is counted as failed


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


Uploader = Callable[[list[Mission], list[int]], Awaitable[float]]


async def ours(missions: list[Mission], ports: list[int], verify: bool = False) -> float:
    links = [MavEndpoint(f"udpout:127.0.0.1:{p}") for p in ports]
    for ln in links:
        await ln.open()
    try:
        await asyncio.sleep(0.2)
        t0 = time.perf_counter()
        clients = [MissionClient(ln, POLICY) for ln in links]
        if verify:
            await asyncio.gather(*(c.upload_verified(m) for c, m in zip(clients, missions, strict=True)))
        else:
            await asyncio.gather(
                *(c.upload(m.sysid, m.wire_items()) for c, m in zip(clients, missions, strict=True))
            )
        return time.perf_counter() - t0
    finally:
        for ln in links:
            ln.close()


async def ours_verified(missions: list[Mission], ports: list[int]) -> float:
    return await ours(missions, ports, verify=True)


async def mavsdk(missions: list[Mission], ports: list[int]) -> float:
    async with MavsdkBackend() as b:
        for p in ports:
            await b.connect(f"udpout:127.0.0.1:{p}")
        for m in missions:
            await b._system(m.sysid, 10.0)
        t0 = time.perf_counter()
        await asyncio.gather(*(b.upload(m) for m in missions))
        return time.perf_counter() - t0


async def _line(proc: asyncio.subprocess.Process, needle: str, deadline: float) -> None:
    """Read ``proc``'s output until a line holds ``needle``; LinkError at ``deadline`` or at its end."""
    assert proc.stdout is not None
    loop = asyncio.get_running_loop()
    while True:
        try:
            raw = await asyncio.wait_for(proc.stdout.readline(), max(deadline - loop.time(), 0.0))
        except TimeoutError:
            raise LinkError(f"MAVProxy: no '{needle}' within the bound") from None
        if not raw:
            raise LinkError(f"MAVProxy ended before '{needle}'")
        if needle in raw.decode(errors="replace"):
            return


async def mavproxy(missions: list[Mission], ports: list[int]) -> float:
    assert MAVPROXY is not None
    loop = asyncio.get_running_loop()
    with tempfile.TemporaryDirectory(prefix="bench-mavproxy-") as tmp:
        procs = []
        for m, p in zip(missions, ports, strict=True):
            wp = Path(tmp) / f"v{m.sysid}.waypoints"
            write_waypoints(wp, m)
            procs.append(
                await asyncio.create_subprocess_exec(
                    MAVPROXY,
                    f"--master=udpout:127.0.0.1:{p}",
                    "--default-modules=wp",
                    f"--state-basedir={tmp}",
                    f"--target-system={m.sysid}",
                    stdin=asyncio.subprocess.PIPE,
                    stdout=asyncio.subprocess.PIPE,
                    stderr=asyncio.subprocess.STDOUT,
                    cwd=tmp,
                )
            )
        try:
            start_by = loop.time() + 60.0
            await asyncio.gather(*(_line(pr, "Detected vehicle", start_by) for pr in procs))
            t0 = time.perf_counter()
            for m, pr in zip(missions, procs, strict=True):
                assert pr.stdin is not None
                pr.stdin.write(f"wp load {Path(tmp) / f'v{m.sysid}.waypoints'}\n".encode())
                await pr.stdin.drain()
            done_by = loop.time() + MAVPROXY_BOUND_S
            await asyncio.gather(
                *(_line(pr, "Got MISSION_ACK: TYPE_MISSION: ACCEPTED", done_by) for pr in procs)
            )
            return time.perf_counter() - t0
        finally:
            for pr in procs:
                if pr.returncode is None:
                    pr.kill()
                await pr.wait()


async def fleet(loss: float, seed: int, upload: Uploader) -> float:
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
        return await upload(missions, ports)
    finally:
        for f in fakes:
            await f.__aexit__(None, None, None)


async def measure(name: str, loss: float, upload: Uploader, out: TextIO) -> tuple[float, int]:
    times, failures = [], 0
    for seed in range(REPEATS):
        try:
            times.append(await fleet(loss, seed * 10, upload))
        except LinkError as exc:
            failures += 1
            print(f"  {name} loss {loss:.0%} seed {seed}: FAILED: {exc}", file=out)
    return (statistics.median(times) if times else math.nan), failures


def _said(name: str, seconds: float, failed: int) -> str:
    """``ours 1.23 s`` (and its failures), or ``MAVSDK failed every try (3 of 3)``: never ``nan s``."""
    if not math.isfinite(seconds):
        return f"{name} failed every try ({failed} of {REPEATS})"
    return f"{name} {seconds:.2f} s" + (f" ({failed} of {REPEATS} failed)" if failed else "")


def _ratio(theirs: float, base: float) -> str:
    """``2.19``, or ``none`` when either side failed every try (never ``nan``)."""
    return f"{theirs / base:.2f}" if math.isfinite(theirs) and math.isfinite(base) else "none"


async def main(out: TextIO) -> None:
    clients: list[tuple[str, Uploader]] = [("ours", ours), ("MAVSDK", mavsdk)]
    if MAVPROXY is not None:
        clients.append(("MAVProxy", mavproxy))
    else:
        print("MAVProxy is not installed: measured without it", file=out)
    fields = []
    for loss in LOSSES:
        row = {name: await measure(name, loss, up, out) for name, up in clients}
        verified = await measure("ours+verify", loss, ours_verified, out)
        base = row["ours"][0]
        said = ", ".join(_said(name, t, f) for name, (t, f) in row.items())
        ratios = ", ".join(
            f"{name}/ours = {_ratio(t, base)}" for name, (t, _) in row.items() if name != "ours"
        )
        print(
            f"loss {loss:.0%}: {said}; {ratios}; {_said('ours with the verify', *verified)}"
            f"  [3 vehicles × {N_ITEMS} items, median of {REPEATS}]",
            file=out,
            flush=True,
        )
        tag = int(loss * 100)
        fields += [f"{name.lower()}_{tag}_s={t:.3f}" for name, (t, _) in row.items()]
        fields += [f"verified_{tag}_s={verified[0]:.3f}"]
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
