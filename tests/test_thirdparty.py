"""Real third-party clients against the fake vehicle (real time, loopback): MAVSDK 4 and MAVProxy."""

from __future__ import annotations

import asyncio
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import pytest
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync

from aoa_rescue.cli import plan_mission_main
from aoa_rescue.link.mavsdk_backend import MavsdkBackend
from aoa_rescue.link.mission import MissionClient
from aoa_rescue.link.transport import MavEndpoint
from aoa_rescue.plan.missions.formats import plan_json, read_waypoints, write_plan, write_waypoints
from aoa_rescue.plan.missions.verify import download_difference
from aoa_rescue.plan.scenario import Autopilot
from aoa_rescue.simulation.autopilot.fake import FakeVehicle, FakeVehicleConfig

from .linkutil import ROOT, example_missions, fake_for, free_udp_port


def er1():  # type: ignore[no-untyped-def]
    return example_missions()[0].missions[1]


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", [Autopilot.ARDUPILOT, Autopilot.PX4])
async def test_mavsdk_uploads_to_and_downloads_from_the_fake(autopilot: Autopilot) -> None:
    m = replace(er1(), autopilot=autopilot)
    port = free_udp_port()
    async with FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}")) as v, MavsdkBackend() as b:
        await b.connect(f"udpout:127.0.0.1:{port}")
        got = await asyncio.wait_for(b.upload_verified(m), 30)
        assert len(got) == len(m.wire_items())
        assert [it.command for it in v.mission.items] == [w.item.command for w in m.wire_items()]


async def test_mavsdk_reads_back_what_our_client_uploaded_and_imports_our_plan(tmp_path: Path) -> None:
    m = replace(er1(), autopilot=Autopilot.PX4)
    port = free_udp_port()
    c = example_missions()[0].team.center
    async with FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}")), MavsdkBackend() as b:
        async with MavEndpoint(f"udpout:127.0.0.1:{port}") as link:
            await MissionClient(link).upload_verified(m)
        await b.connect(f"udpout:127.0.0.1:{port}")
        system = await b._system(m.sysid, 10.0)
        plugin = MissionRawAsync(system)
        downloaded = await asyncio.wait_for(plugin.download_mission(), 30)
        assert len(downloaded) == len(m.items)
        for w, r in zip(m.wire_items(), downloaded, strict=True):
            assert (r.seq, r.command, r.x, r.y) == (w.seq, w.item.command, w.item.lat_e7, w.item.lon_e7)
        path = tmp_path / "er1.plan"
        write_plan(path, plan_json(m, 500.0, c.lat_deg, c.lon_deg, 5.0))
        imported = (await plugin.import_qgroundcontrol_mission(str(path))).mission_items
    assert [r.command for r in imported] == [int(it.command) for it in m.items]
    for it, r in zip(m.items, imported, strict=True):
        if it.has_position:
            assert (r.x, r.y) == (it.lat_e7, it.lon_e7) and r.z == pytest.approx(it.alt_m)
            assert r.param1 == pytest.approx(it.param1) and r.param2 == pytest.approx(it.param2)


@contextmanager
def fake_in_thread(config: FakeVehicleConfig) -> Iterator[FakeVehicle]:
    """A fake vehicle on its own event loop in a thread, for a third-party program in a subprocess."""
    ready = threading.Event()
    holder: dict[str, object] = {}

    def run() -> None:
        async def main() -> None:
            stop = asyncio.Event()
            holder["stop"], holder["loop"] = stop, asyncio.get_running_loop()
            async with FakeVehicle(config) as v:
                holder["vehicle"] = v
                ready.set()
                await stop.wait()

        asyncio.run(main())

    t = threading.Thread(target=run, daemon=True)
    t.start()
    assert ready.wait(10)
    try:
        yield holder["vehicle"]  # type: ignore[misc]
    finally:
        loop: asyncio.AbstractEventLoop = holder["loop"]  # type: ignore[assignment]
        loop.call_soon_threadsafe(holder["stop"].set)  # type: ignore[attr-defined]
        t.join(10)


MAVPROXY = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent))


@pytest.mark.slow
@pytest.mark.skipif(
    MAVPROXY is None, reason="MAVProxy is not installed (make test installs it with --no-deps)"
)
def test_mavproxy_loads_our_waypoints_file_onto_the_fake(tmp_path: Path) -> None:
    """MAVProxy, headless, with only its wp module (its terrain module would look up an internet host)."""
    m = er1()
    wp = tmp_path / "er1.waypoints"
    write_waypoints(wp, m)
    port = free_udp_port()
    with fake_in_thread(fake_for(m, f"udpin:127.0.0.1:{port}", ready_after_s=0.0)) as v:
        proc = subprocess.Popen(
            [
                str(MAVPROXY),
                f"--master=udpout:127.0.0.1:{port}",
                "--default-modules=wp",
                f"--state-basedir={tmp_path}",
                f"--target-system={m.sysid}",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=tmp_path,
        )
        assert proc.stdin is not None and proc.stdout is not None
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)  # type: ignore[arg-type]
        reader.start()
        deadline = time.monotonic() + 60
        try:
            # MAVProxy says when it has heard the vehicle; loading before that would go nowhere
            while not any("Detected vehicle" in ln for ln in lines):
                assert time.monotonic() < deadline and proc.poll() is None, "".join(lines)
                time.sleep(0.1)
            proc.stdin.write(f"wp load {wp}\n")
            proc.stdin.flush()
            while len(v.mission.items) != len(m.wire_items()) and time.monotonic() < deadline:
                time.sleep(0.2)
            proc.stdin.write("exit\n")
            proc.stdin.close()
            proc.wait(15)
            reader.join(5)
            out = "".join(lines)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert "Got MISSION_ACK: TYPE_MISSION: ACCEPTED" in out, out
        stored = list(v.mission.items)
    loaded = read_waypoints(wp)
    assert len(stored) == len(loaded.items) + 1
    for sent, got in zip(loaded.items, stored[1:], strict=True):
        assert download_difference(sent, got) is None


def _scenario_with_ports(tmp_path: Path, ports: list[int]) -> Path:
    text = (ROOT / "missions" / "single-trf.toml").read_text()
    for i, p in enumerate(ports):
        text = text.replace(f"udpout:127.0.0.1:1455{i + 1}", f"udpout:127.0.0.1:{p}")
    path = tmp_path / "s.toml"
    path.write_text(text)
    return path


@pytest.mark.slow
def test_plan_mission_upload_against_three_fake_vehicle_processes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`plan-mission --upload` with three `aoa-rescue fake-vehicle` processes; then with one missing."""
    team = example_missions()[0]
    ports = [free_udp_port() for _ in team.missions]
    scenario = _scenario_with_ports(tmp_path, ports)
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "aoa_rescue.cli",
                "fake-vehicle",
                "--sysid",
                str(m.sysid),
                "--listen",
                f"udpin:127.0.0.1:{p}",
                "--home",
                f"{m.home_lat_e7 / 1e7},{m.home_lon_e7 / 1e7}",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for m, p in zip(team.missions, ports, strict=True)
    ]
    try:
        time.sleep(1.0)
        assert plan_mission_main([str(scenario), "--out", str(tmp_path / "out"), "--upload"]) == 0
        out = capsys.readouterr().out
        for m in team.missions:
            assert f"{m.label}: uploaded and verified" in out
        procs[2].terminate()
        procs[2].wait(10)
        assert plan_mission_main([str(scenario), "--out", str(tmp_path / "out"), "--upload"]) == 1
        out = capsys.readouterr().out
        assert (
            "alpha/er2 (sysid 3): FAILED: mission upload to sysid 3: MISSION_COUNT timed out after 5 × 1.5 s"
            in out
        )
        assert "alpha/er1 (sysid 2): uploaded and verified" in out
        assert (
            plan_mission_main(
                [str(scenario), "--out", str(tmp_path / "out"), "--upload", "--backend", "mavsdk"]
            )
            == 1
        )
        out = capsys.readouterr().out
        assert (
            "alpha/cr (sysid 1): uploaded and verified" in out
            and "alpha/er2 (sysid 3): FAILED: MAVSDK" in out
        )
    finally:
        for p in procs:
            p.terminate()
            p.wait(10)
