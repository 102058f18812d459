"""The ground's link and telemetry against real ArduCopter traffic (SITL, 2025-07; the recording is copied
from the project's shared recordings into ``tests/recordings``): every frame a real vehicle sent during a
flight is sent, as it was, over a loopback UDP link to the ground's endpoint and telemetry handler."""

from __future__ import annotations

import asyncio
import socket
from dataclasses import replace
from pathlib import Path
from typing import Any

from pymavlink import mavutil

from aoa_rescue.ground.events import EventLog
from aoa_rescue.ground.vehicles import Telemetry, VehicleState
from aoa_rescue.link.transport import MavEndpoint
from aoa_rescue.plan.missions.items import MavCmd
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


async def test_an_agent_over_a_real_arducopter_flight_downloads_once_and_is_ready(tmp_path: Path) -> None:
    """Issue 22 §3: ArduPilot's MISSION_CURRENT counts the mission without its home item (6 items
    uploaded, ``total: 5``); the agent compared it with its own count, so on a real ArduCopter every
    MISSION_CURRENT (1 Hz) started another download and the pre-flight check never saw it ready. Fed
    every frame of the recorded flight, with the mission the recorded ground uploaded as its download,
    the agent starts no download and is ready once GNSS time and a position are in."""
    from aoa_rescue.link.codec import item_of
    from aoa_rescue.onboard.agent import _Mission

    from .test_onboard_parts import _agent

    log = mavutil.mavlink_connection(str(FLIGHT.with_name("flight.gcs.tlog")))
    uploaded: dict[int, object] = {}
    while (m := log.recv_match(type="MISSION_ITEM_INT")) is not None:
        uploaded[int(m.seq)] = item_of(m)
    items = [uploaded[s] for s in sorted(uploaded)]
    assert len(items) == 6
    a: Any = _agent(tmp_path)
    a.cfg = replace(a.cfg, vehicle=next(v for v in a.cfg.team.vehicles if v.sysid == 1))  # the recording's
    stops = {
        q: 0 for q, it in enumerate(items) if q > 0 and it.command == MavCmd.NAV_WAYPOINT and it.param1 > 0
    }
    a.state.mission, a.state.mission_total = _Mission(stops, items), a._counted(items)
    a.state.health["receiver"] = "ok"
    downloads = []
    a._download_later = lambda: downloads.append(1)
    vehicle = mavutil.mavlink_connection(str(FLIGHT))
    currents = 0
    while (msg := vehicle.recv_match()) is not None:
        currents += msg.get_type() == "MISSION_CURRENT"
        a._on_message(msg)
    assert currents > 50 and downloads == []
    assert a.not_ready() is None, a.not_ready()
    a.outbox.close()
