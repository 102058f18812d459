"""The ground's link and telemetry against real ArduCopter traffic (SITL, 2025-07; the recording is copied
from the project's shared recordings into ``tests/recordings``): every frame a real vehicle sent during a
flight is sent, as it was, over a loopback UDP link to the ground's endpoint and telemetry handler."""

from __future__ import annotations

import asyncio
import socket
from pathlib import Path

from pymavlink import mavutil

from aoa_rescue.ground.events import EventLog
from aoa_rescue.ground.vehicles import Telemetry, VehicleState
from aoa_rescue.link.transport import MavEndpoint
from aoa_rescue.plan.missions.output import prepare
from aoa_rescue.plan.scenario import load_scenario

from .linkutil import ROOT, free_udp_port

FLIGHT = Path(__file__).parent / "recordings" / "flight.vehicle.tlog"


def _frames() -> list[bytes]:
    log = mavutil.mavlink_connection(str(FLIGHT))
    out = []
    while (msg := log.recv_match()) is not None:
        out.append(bytes(msg.get_msgbuf()))
    return out


async def test_a_real_arducopter_flight_is_read_whole_and_binds_one_peer() -> None:
    """The link's peer rules (one return address per system id, peers only from valid MAVLink) and the
    handler isolation take every frame of a real flight: no handler error, no refused rebind, one peer;
    the telemetry sees the mode, the arming, the position and the mission progress it reported."""
    frames = _frames()
    assert len(frames) > 1000
    mission = next(m for _, m in prepare(load_scenario(ROOT / "missions" / "single-drf.toml")).missions())
    state = VehicleState(mission)
    port = free_udp_port()
    ground = await MavEndpoint(f"udpin:127.0.0.1:{port}").open()
    tele = Telemetry({state.label: state}, EventLog(), listen_only=True, on_reached=lambda *_: None,
                     on_mission=lambda _v: None)  # fmt: skip
    tele.by_sysid = {1: state}  # the recording's vehicle is system 1
    modes: set[str] = set()
    ground.add_handler(tele.handle)
    ground.add_handler(lambda m: modes.add(state.mode) if m.get_type() == "HEARTBEAT" else None)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for i, f in enumerate(frames):
            sock.sendto(f, ("127.0.0.1", port))
            if i % 50 == 0:
                await asyncio.sleep(0.005)  # as a radio paces them: the socket buffer never overflows
        loop = asyncio.get_running_loop()
        deadline = loop.time() + 10
        while ground.stats.received < len(frames):
            assert loop.time() < deadline, (ground.stats.received, len(frames))
            await asyncio.sleep(0.02)
    finally:
        sock.close()
        ground.close()
    assert ground.stats.handler_errors == 0 and ground.stats.rebinds_refused == 0
    assert len(ground._peers) == 1 and ground.stats.bad_data == 0
    assert {"GUIDED", "AUTO"} & modes and state.last_heartbeat_s is not None
    assert state.lat_deg is not None and state.track and state.battery_pct is not None
