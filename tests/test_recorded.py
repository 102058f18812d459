"""The ground's link and telemetry against real ArduCopter traffic (SITL, 2025-07; the recording is copied
from the project's shared recordings into ``tests/recordings``): every frame a real vehicle sent during a
flight is sent, as it was, over a loopback UDP link to the ground's endpoint and telemetry handler."""

from __future__ import annotations

import asyncio
import json
import math
import socket
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

from aoa_rescue.ground.events import EventLog
from aoa_rescue.ground.vehicles import Telemetry, VehicleState
from aoa_rescue.link.mission import check_download
from aoa_rescue.link.transport import MavEndpoint
from aoa_rescue.plan.missions.items import MavCmd, Mission, MissionItem
from aoa_rescue.plan.missions.output import prepare
from aoa_rescue.plan.missions.verify import download_difference
from aoa_rescue.plan.scenario import Autopilot, load_scenario
from aoa_rescue.simulation.autopilot.config import FakeVehicleConfig
from aoa_rescue.simulation.autopilot.fake import FakeVehicle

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
    from aoa_rescue.onboard.stops import MissionCopy

    from .test_onboard_parts import _agent

    log = mavutil.mavlink_connection(str(FLIGHT.with_name("flight.gcs.tlog")))
    uploaded: dict[int, object] = {}
    while (m := log.recv_match(type="MISSION_ITEM_INT")) is not None:
        uploaded[int(m.seq)] = item_of(m)
    items = [uploaded[s] for s in sorted(uploaded)]
    assert len(items) == 6
    a: Any = _agent(tmp_path, sysid=1)  # the recording's vehicle
    stops = {
        q: 0 for q, it in enumerate(items) if q > 0 and it.command == MavCmd.NAV_WAYPOINT and it.param1 > 0
    }
    a.autopilot.mission, a.autopilot.mission_total = MissionCopy(stops, items), a.autopilot.counted(items)
    a.state.health["receiver"] = "ok"
    downloads = []
    a.autopilot.download_later = lambda: downloads.append(1)
    vehicle = mavutil.mavlink_connection(str(FLIGHT))
    currents = 0
    while (msg := vehicle.recv_match()) is not None:
        currents += msg.get_type() == "MISSION_CURRENT"
        a.autopilot.on_message(msg)
    assert currents > 50 and downloads == []
    assert a.not_ready() is None, a.not_ready()
    a.outbox.close()


ROUNDTRIP = json.loads((FLIGHT.with_name("mission-roundtrip.json")).read_text())
_FIELDS = (
    "frame",
    "command",
    "current",
    "autocontinue",
    "param1",
    "param2",
    "param3",
    "param4",
    "x",
    "y",
    "z",
)


def _num(v: object) -> float:
    return math.nan if v == "NaN" else float(v)  # type: ignore[arg-type]


def _recorded_item(d: dict[str, Any]) -> MissionItem:
    return MissionItem(
        MavCmd(d["command"]), d["frame"], *(_num(d[f"param{i}"]) for i in range(1, 5)),
        int(d["x"]), int(d["y"]), _num(d["z"]), bool(d["autocontinue"]),
    )  # fmt: skip


def test_every_recorded_arducopter_download_verifies_against_what_was_uploaded() -> None:
    """Issue 22 §1–2: the verify judged by a real vehicle. Each MISSION_ITEM_INT download of the recorded
    round trip (before and after home was set) passes item for item against the items as sent, though
    ArduCopter changed frames, altitudes (30.1 → 30.099998), holds (24.28 → 24), radii and yaws; the
    same download with one waypoint moved by 1e-7°, or an altitude off by 2 cm, fails."""
    sent = [_recorded_item(d) for d in ROUNDTRIP["sent"]]
    for key in ("downloaded_mission_request_int", "downloaded_mission_request_int_after_home_set"):
        got = [_recorded_item(d) for d in ROUNDTRIP[key]]
        assert len(got) == len(sent) == 9
        for s, g in list(zip(sent, got, strict=True))[1:]:  # seq 0 is the vehicle's home
            assert download_difference(s, g) is None, (key, s, g)
        moved = replace(got[4], lat_e7=got[4].lat_e7 + 1)
        assert download_difference(sent[4], moved) is not None
        assert download_difference(sent[2], replace(got[2], alt_m=got[2].alt_m + 0.02)) is not None
    mission = Mission("recorded", "copter", 1, Autopilot.ARDUPILOT, 465190000, 65668000, tuple(sent[1:]))
    check_download(
        mission, [_recorded_item(d) for d in ROUNDTRIP["downloaded_mission_request_int_after_home_set"]]
    )


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        fa, fb = float(np.float32(_num(a))), float(np.float32(_num(b)))
        return (math.isnan(fa) and math.isnan(fb)) or fa == fb
    return a == b


async def test_the_fake_stores_and_gives_back_what_arducopter_did() -> None:
    """Issue 22 §1: the fake vehicle judged by the recording, not by our verify. The recorded upload sent to
    the fake ArduPilot (home as the recording's: 375.1 m AMSL); it asks for every item with the legacy
    MISSION_REQUEST, as ArduCopter did; its MISSION_REQUEST_INT and legacy MISSION_REQUEST downloads equal
    ArduCopter's field by field (float32-exact), home included."""
    port = free_udp_port()
    cfg = FakeVehicleConfig(
        1, f"udpin:127.0.0.1:{port}", 46.519, 6.5668, home_alt_amsl_m=375.1, ready_after_s=0.0
    )
    sent = ROUNDTRIP["sent"]
    async with FakeVehicle(cfg) as v, MavEndpoint(f"udpout:127.0.0.1:{port}") as link:
        mav = link.mav
        with link.expect(lambda m: m.get_srcSystem() == 1 and m.get_type().startswith("MISSION_")) as q:
            link.send(mav.mission_count_encode(1, 1, len(sent), 0), 1)
            requests = []
            while True:
                m = await asyncio.wait_for(q.get(), 5)
                if m.get_type() == "MISSION_ACK":
                    assert m.type == 0
                    break
                requests.append((m.get_type(), int(m.seq)))
                d = sent[int(m.seq)]
                link.send(mav.mission_item_int_encode(
                    1, 1, d["seq"], d["frame"], d["command"], d["current"], d["autocontinue"],
                    *(_num(d[f"param{i}"]) for i in range(1, 5)), d["x"], d["y"], _num(d["z"]), 0), 1)  # fmt: skip
            assert requests == [("MISSION_REQUEST", s) for s in range(len(sent))]
            for encode, key, kind in (
                (
                    mav.mission_request_int_encode,
                    "downloaded_mission_request_int_after_home_set",
                    "MISSION_ITEM_INT",
                ),
                (mav.mission_request_encode, "downloaded_mission_request_legacy", "MISSION_ITEM"),
            ):
                for want in ROUNDTRIP[key]:
                    link.send(encode(1, 1, want["seq"], 0), 1)
                    got = (await asyncio.wait_for(q.get(), 5)).to_dict()
                    assert got["mavpackettype"] == kind
                    if kind == "MISSION_ITEM" and want["seq"] == 0:
                        continue  # recorded before the EKF had a home: zeros
                    differ = [f for f in _FIELDS if not _same(got[f], want[f])]
                    assert differ == [], (key, want["seq"], {f: (got[f], want[f]) for f in differ})
        assert v.mission.items


def _recorded_flight() -> tuple[list[MissionItem], dict[int, float]]:
    """The recorded flight's uploaded items (home first) and, for each seq, when ArduCopter reported it
    reached, in seconds after MAV_CMD_MISSION_START was accepted."""
    from aoa_rescue.link.codec import item_of

    log = mavutil.mavlink_connection(str(FLIGHT.with_name("flight.gcs.tlog")))
    up: dict[int, MissionItem] = {}
    while (m := log.recv_match(type="MISSION_ITEM_INT")) is not None:
        up[int(m.seq)] = item_of(m)
    vehicle = mavutil.mavlink_connection(str(FLIGHT))
    start, reached = None, {}
    while (m := vehicle.recv_match(type=["COMMAND_ACK", "MISSION_ITEM_REACHED"])) is not None:
        if m.get_type() == "COMMAND_ACK" and m.command == 300 and m.result == 0:
            start = m._timestamp
        elif m.get_type() == "MISSION_ITEM_REACHED" and start is not None:
            reached[int(m.seq)] = m._timestamp - start
    return [up[s] for s in sorted(up)], reached


def test_the_schedule_and_the_fake_fly_the_recorded_flight_within_seconds() -> None:
    """Issue 22 §6: take-off (spool-up, then the climb), the legs and holds, and the RTL (home at altitude,
    RTL_LOIT_TIME, the descent to LAND_ALT_LOW and at LAND_SPEED, disarm after touch-down) as the recorded
    ArduCopter flew them: each item's MISSION_ITEM_REACHED within 2 s, in the planner's schedule and in the
    fake vehicle alike. The straight return and descent of before ended 27 s early."""
    from aoa_rescue.plan.missions.kinematics import Kinematics
    from aoa_rescue.plan.missions.schedule import fly
    from aoa_rescue.simulation.autopilot.flight import Flight

    items, recorded = _recorded_flight()
    assert sorted(recorded) == [1, 2, 3, 4, 5] and recorded[5] == pytest.approx(109.8, abs=0.2)
    home = items[0]
    mission = Mission(
        "recorded", "copter", 1, Autopilot.ARDUPILOT, home.lat_e7, home.lon_e7, tuple(items[1:])
    )
    track = fly(mission, Kinematics(5.0, 2.5), home.lat_deg, home.lon_deg)
    planned = {i + 1: depart for i, (_, depart) in track.reached_s.items()}  # wire seq: home is 0
    t, flown = [0.0], {}
    flight = Flight(home.lat_deg, home.lon_deg, on_reached=lambda s: flown.setdefault(s, t[0]))
    flight.load(items)
    flight.armed = True
    flight.start_mission()
    while flight.armed and t[0] < 300.0:
        flight.step(0.05)
        t[0] += 0.05
    for seq, when in recorded.items():
        assert planned[seq] == pytest.approx(when, abs=2.0), (seq, planned[seq], when)
        assert flown[seq] == pytest.approx(when, abs=2.0), (seq, flown[seq], when)


def test_readiness_over_the_recorded_boot_names_arducopters_own_reasons() -> None:
    """Issue 22 §6: a readiness time-out said ``pre-arm checks failing`` and not the autopilot's reason,
    which came only as STATUSTEXT. Over the recorded boot (13 arm attempts refused) the missing list
    carries the reasons of the newest refusal, all of them (ArduCopter sends several at once), and is
    empty once the EKF uses GPS (40.8 s), when the recorded arming was accepted."""
    from aoa_rescue.link.health import Readiness

    log = mavutil.mavlink_connection(str(FLIGHT.with_name("boot.vehicle.tlog")))
    r, t0, seen = Readiness(), None, []
    while (m := log.recv_match()) is not None:
        t0 = m._timestamp if t0 is None else t0
        r.update(m)
        seen.append((m._timestamp - t0, r.missing()))
    at_6s = next(missing for t, missing in seen if t > 6.0)
    assert "pre-arm checks failing (Arm: Accels inconsistent; Arm: AHRS: waiting for home)" in at_6s
    at_25s = next(missing for t, missing in seen if t > 25.0)
    assert "pre-arm checks failing (Arm: Need Position Estimate)" in at_25s
    ready_at = next(t for t, missing in seen if t > 1.0 and not missing)
    assert ready_at == pytest.approx(40.8, abs=0.3)
