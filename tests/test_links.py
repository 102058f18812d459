"""Links a real vehicle uses: a TCP client (SITL's serial ports are TCP servers) that reconnects after the
vehicle restarts, and a serial port (a pseudo-terminal) behind which a telemetry radio carries two vehicles."""

from __future__ import annotations

import asyncio
import os
import re
import select
import socket
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from aoa_rescue.cli import main
from aoa_rescue.errors import EndpointError
from aoa_rescue.link.errors import LinkError
from aoa_rescue.link.fleet import upload_with
from aoa_rescue.link.mission import MissionClient
from aoa_rescue.link.transport import MavEndpoint, parse_endpoint
from aoa_rescue.simulation.autopilot.fake import FakeVehicle

from .linkutil import ROOT, example_missions, fake_for, free_udp_port


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_link_forms() -> None:
    assert parse_endpoint("/dev/ttyUSB0:57600").mode == "serial"
    assert parse_endpoint("serial:/dev/ttyAMA0:921600").port == 921600
    assert parse_endpoint("tcp:127.0.0.1:5760").mode == "tcp"
    with pytest.raises(EndpointError, match="baud rate 12345"):
        parse_endpoint("/dev/ttyUSB0:12345")
    with pytest.raises(EndpointError, match="expected udpin:HOST:PORT"):
        parse_endpoint("tcp:127.0.0.1")


def test_tcp_upload_verify_and_reconnect_after_the_vehicle_restarts() -> None:
    """Upload and verify over ``tcp:``; the vehicle's process restarts on the same port; the client connects
    again by itself and the next download works."""
    port = free_tcp_port()
    m = example_missions()[0].missions[1]
    cfg = fake_for(m, f"tcpin:127.0.0.1:{port}", ready_after_s=0.0)

    async def run() -> int:
        async with FakeVehicle(cfg):
            link = await MavEndpoint(f"tcp:127.0.0.1:{port}", heartbeat_s=1.0).open()
            client = MissionClient(link)
            await client.upload_verified(m)
            first = len(await client.download(m.sysid))
        await asyncio.wait_for(_until(lambda: not link.connected), 5.0)
        async with FakeVehicle(cfg) as again:
            await asyncio.wait_for(_until(lambda: link.connected), 10.0)
            client = MissionClient(link)
            await client.upload(m.sysid, m.wire_items())
            got = await client.download(m.sysid)
            assert len(got) == first == len(again.mission.items)
        link.close()
        return first

    assert asyncio.run(run()) == len(m.wire_items())


async def _until(cond: Callable[[], bool]) -> None:
    while not cond():
        await asyncio.sleep(0.05)


def test_tcp_client_to_nothing_is_a_named_error() -> None:
    port = free_tcp_port()

    async def run() -> None:
        await MavEndpoint(f"tcp:127.0.0.1:{port}").open()

    with pytest.raises(LinkError, match=rf"tcp:127.0.0.1:{port}: cannot open"):
        asyncio.run(run())


@contextmanager
def radio(vehicle_ports: list[int]) -> Iterator[str]:
    """A telemetry radio pair: the ground side is a pseudo-terminal (its path is yielded); on the air side
    every byte the ground writes reaches every vehicle (UDP to each), and what any vehicle sends comes out
    of the ground's port, as one SiK radio network carrying several system ids."""
    master, slave = os.openpty()
    path = os.ttyname(slave)
    air = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    air.bind(("127.0.0.1", 0))
    stop = threading.Event()

    def relay() -> None:
        while not stop.is_set():
            ready, _, _ = select.select([master, air], [], [], 0.05)
            if master in ready:
                data = os.read(master, 4096)
                for p in vehicle_ports:
                    air.sendto(data, ("127.0.0.1", p))
            if air in ready:
                data, _ = air.recvfrom(4096)
                os.write(master, data)

    t = threading.Thread(target=relay, daemon=True)
    t.start()
    try:
        yield path
    finally:
        stop.set()
        t.join(2)
        air.close()
        os.close(master)
        os.close(slave)


def test_one_serial_radio_carries_two_vehicles() -> None:
    """A serial link (``DEVICE:BAUD``) to a pseudo-terminal; two vehicles behind one radio; both missions
    upload and verify at the same time, each to its own system id."""
    tm = example_missions()[0]
    missions = tm.missions[1:]
    ports = [free_udp_port() for _ in missions]

    async def run(path: str) -> list[bool]:
        url = f"{path}:57600"
        fakes = [
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{p}", ready_after_s=0.0))
            for m, p in zip(missions, ports, strict=True)
        ]
        for f in fakes:
            await f.__aenter__()
        try:
            async with MavEndpoint(url, heartbeat_s=0.5) as link:
                await asyncio.sleep(1.0)  # the vehicles learn the radio's address from the heartbeat
                outcomes = await upload_with({url: MissionClient(link)}, [(m, url) for m in missions])
                for o in outcomes:
                    assert o.ok, o.line()
                return [o.ok for o in outcomes]
        finally:
            for f in fakes:
                await f.__aexit__(None, None, None)

    with radio(ports) as path:
        assert asyncio.run(run(path)) == [True, True]


@pytest.mark.slow
def test_run_simulates_tcp_links(tmp_path: Path) -> None:
    """A scenario whose vehicles are reached by ``tcp:`` flies end to end in simulation (the fake vehicles
    are TCP servers, as SITL is)."""
    text = (ROOT / "missions" / "single-drf.toml").read_text()
    text = re.sub(r"udpout:127\.0\.0\.1:\d+", lambda _m: f"tcp:127.0.0.1:{free_tcp_port()}", text)
    path = tmp_path / "tcp.toml"
    path.write_text(text)
    assert main(["run", str(path), "--simulate", "--json", "--out", str(tmp_path / "o")]) == 0
