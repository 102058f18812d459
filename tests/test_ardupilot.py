"""What a real ArduCopter does, and the ground station coping with it: telemetry only when asked, readiness
with its reasons, MISSION_SET_CURRENT in AUTO, and a team whose CR measures every explorer stop however
long the legs take (against the fake vehicle's ArduPilot dialect, which follows the observed behaviour)."""

from __future__ import annotations

import asyncio
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from aoa_rescue import vclock
from aoa_rescue.ground import vehicles as ground
from aoa_rescue.ground.inflight import InFlight
from aoa_rescue.ground.service import Ground, prepare_operation
from aoa_rescue.link.commands import VehicleControl
from aoa_rescue.link.errors import CommandError, NotReadyError
from aoa_rescue.link.mission import MissionClient
from aoa_rescue.link.transport import MavEndpoint, Message
from aoa_rescue.plan.missions import builder
from aoa_rescue.plan.missions.items import Mission
from aoa_rescue.plan.scenario import Autopilot, load_scenario
from aoa_rescue.simulation import fleet as simfleet
from aoa_rescue.simulation.autopilot.fake import FakeVehicle
from aoa_rescue.simulation.fleet import SimulatedFleet

from .linkutil import example_missions, fake_for, free_udp_port
from .test_run import with_free_ports


def er1(autopilot: Autopilot = Autopilot.ARDUPILOT) -> Mission:
    m = example_missions()[0].missions[1]
    return replace(m, autopilot=autopilot)


async def _types_heard(link: MavEndpoint, sysid: int, seconds: float) -> dict[str, int]:
    counts: dict[str, int] = {}

    def seen(m: Message) -> bool:
        return bool(m.get_srcSystem() == sysid)

    with link.expect(seen) as q:
        await asyncio.sleep(seconds)
        while not q.empty():
            t = q.get_nowait().get_type()
            counts[t] = counts.get(t, 0) + 1
    return counts


def test_arducopter_streams_nothing_until_asked() -> None:
    """HEARTBEAT only; then SET_MESSAGE_INTERVAL turns on one message at its period, REQUEST_DATA_STREAM a
    group; the PX4 dialect streams from the start."""
    port = free_udp_port()
    m = er1()

    async def main() -> tuple[dict[str, int], dict[str, int], dict[str, int]]:
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}")),
            MavEndpoint(f"udpout:127.0.0.1:{port}", heartbeat_s=1.0) as link,
        ):
            silent = await _types_heard(link, m.sysid, 5.0)
            link.send(link.mav.command_long_encode(m.sysid, 1, 511, 0, 33, 200_000, 0, 0, 0, 0, 0), m.sysid)
            one = await _types_heard(link, m.sysid, 5.0)
            link.send(link.mav.request_data_stream_encode(m.sysid, 1, 2, 1, 1), m.sysid)
            group = await _types_heard(link, m.sysid, 5.0)
            return silent, one, group

    silent, one, group = vclock.run(main())
    assert set(silent) == {"HEARTBEAT"}, silent
    assert 20 <= one["GLOBAL_POSITION_INT"] <= 30 and "SYS_STATUS" not in one  # 5 Hz for 5 s
    assert {"SYS_STATUS", "MISSION_CURRENT", "GPS_RAW_INT", "EXTENDED_SYS_STATE"} <= set(group)

    port = free_udp_port()
    px4 = er1(Autopilot.PX4)

    async def px4_main() -> dict[str, int]:
        async with (
            FakeVehicle(fake_for(px4, f"udpin:127.0.0.1:{port}")),
            MavEndpoint(f"udpout:127.0.0.1:{port}", heartbeat_s=1.0) as link,
        ):
            return await _types_heard(link, px4.sysid, 3.0)

    assert {"GLOBAL_POSITION_INT", "MISSION_CURRENT", "SYS_STATUS"} <= set(vclock.run(px4_main()))


def test_readiness_is_not_the_first_position_and_refusals_carry_reasons() -> None:
    """Before its position estimate the vehicle sends 0,0, no fix, EKF flags without a position and failing
    pre-arm checks: wait_ready names each; a mode that needs a position is refused with the autopilot's
    words; once ready (20 s of virtual time), wait_ready returns."""
    port = free_udp_port()
    m = er1()

    async def main() -> tuple[NotReadyError, CommandError, float]:
        loop = asyncio.get_running_loop()
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}", ready_after_s=20.0)),
            MavEndpoint(f"udpout:127.0.0.1:{port}", heartbeat_s=1.0) as link,
        ):
            ctl = VehicleControl(link, m.sysid, m.autopilot)
            with pytest.raises(NotReadyError) as early:
                await ctl.wait_ready(timeout_s=5.0)
            with pytest.raises(CommandError) as mode:
                await ctl.set_mode("AUTO")
            await ctl.wait_ready(timeout_s=60.0)
            return early.value, mode.value, loop.time()

    early, mode, t = vclock.run(main())
    text = str(early)
    for words in (
        "position 0,0",
        "GPS fix type 1",
        "EKF not using an absolute position",
        "pre-arm checks failing",
    ):
        assert words in text, text
    assert "requires position" in str(mode)
    assert t >= 20.0


def test_an_armed_copter_that_does_not_take_off_disarms_itself() -> None:
    """As ArduCopter (DISARM_DELAY 10 s): armed in GUIDED on the ground, no take-off: disarmed, and said."""
    port = free_udp_port()
    m = er1()

    async def main() -> tuple[bool, bool, list[str]]:
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}", ready_after_s=0.0)) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}", heartbeat_s=1.0) as link,
        ):
            ctl = VehicleControl(link, m.sysid, m.autopilot)
            await ctl.wait_ready(10.0)
            await ctl.set_mode("GUIDED")
            texts: list[str] = []
            with link.expect(lambda x: x.get_type() == "STATUSTEXT") as q:
                await ctl.arm()
                await asyncio.sleep(5.0)
                armed_at_5 = v.flight.armed
                await asyncio.sleep(7.0)
                while not q.empty():
                    texts.append(str(q.get_nowait().text))
            return armed_at_5, v.flight.armed, texts

    at_5, at_12, texts = vclock.run(main())
    assert at_5 and not at_12
    assert any("Disarming" in t for t in texts)


@pytest.mark.slow  # the default tier keeps within its 5 minutes
def test_set_current_in_auto_flies_that_item_at_once() -> None:
    """MISSION_SET_CURRENT during a hold ends it (ArduPilot's set_current_cmd): how the ground ends the CR's."""
    port = free_udp_port()
    cr = example_missions()[0].missions[0]

    async def main() -> tuple[float, float]:
        loop = asyncio.get_running_loop()
        async with (
            FakeVehicle(fake_for(cr, f"udpin:127.0.0.1:{port}", ready_after_s=0.0)) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}", heartbeat_s=1.0) as link,
        ):
            client = MissionClient(link)
            await client.upload_verified(cr)
            await VehicleControl(link, cr.sysid, cr.autopilot).start_mission()
            while v.flight.current_seq != cr.stop_seqs()[0] or v.flight._hold_left_s is None:
                await asyncio.sleep(0.5)
            t_hold = loop.time()
            rtl = len(cr.wire_items()) - 1
            await client.set_current(cr.sysid, rtl)
            while v.flight.armed:
                await asyncio.sleep(0.5)
            return t_hold, loop.time()

    t_hold, t_landed = vclock.run(main())
    hold = cr.items[cr.stop_items[0]].param1
    assert t_landed - t_hold < 60.0 < hold  # home long before the hold bound would have ended


@pytest.mark.parametrize("knows_the_command", [True, False])
def test_the_current_item_is_set_with_do_set_mission_current_or_the_old_message(
    knows_the_command: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 22 §3: both in-flight interventions rested on MISSION_SET_CURRENT, which ArduPilot marks
    "slated to be removed". The ground sends MAV_CMD_DO_SET_MISSION_CURRENT (as recorded on ArduCopter:
    COMMAND_ACK ACCEPTED, then MISSION_CURRENT); firmware that answers UNSUPPORTED gets the message."""
    from aoa_rescue.link.errors import MavResult
    from aoa_rescue.simulation.autopilot import fake as fake_module

    seen: list[str] = []
    real = fake_module.FakeVehicle._on_message

    def spy(self: Any, msg: Any) -> None:
        t = msg.get_type()
        if t == "MISSION_SET_CURRENT" or (t == "COMMAND_LONG" and int(msg.command) == 224):
            seen.append(t)
            if t == "COMMAND_LONG" and not knows_the_command:
                self.commands.ack(msg, MavResult.UNSUPPORTED)
                return
        real(self, msg)

    monkeypatch.setattr(fake_module.FakeVehicle, "_on_message", spy)
    port = free_udp_port()
    cr = example_missions()[0].missions[0]

    async def main() -> int:
        async with (
            FakeVehicle(fake_for(cr, f"udpin:127.0.0.1:{port}", ready_after_s=0.0)) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}", heartbeat_s=1.0) as link,
        ):
            client = MissionClient(link)
            await client.upload_verified(cr)
            await client.set_current(cr.sysid, 2)
            return v.flight.current_seq

    assert vclock.run(main()) == 2
    assert seen == (["COMMAND_LONG"] if knows_the_command else ["COMMAND_LONG", "MISSION_SET_CURRENT"])


def _slow_explorers(monkeypatch: pytest.MonkeyPatch, jerk_m_s3: float) -> None:
    """The explorers fly their legs much slower than the plan assumes (a heavier or windier day); called
    again, it replaces the slowness set before (it wraps the real class, not the last wrapper)."""
    from aoa_rescue.simulation.autopilot.config import FakeVehicleConfig

    def config(**kw: Any) -> Any:
        if kw["sysid"] != 1:
            kw["jerk_m_s3"] = jerk_m_s3
        return FakeVehicleConfig(**kw)

    monkeypatch.setattr(simfleet, "FakeVehicleConfig", config)


async def _fly(path: Path, out: Path) -> tuple[Ground, Any]:
    sc = load_scenario(path)
    async with Ground(prepare_operation(sc, out), out, fleet=SimulatedFleet(sc), fresh=True) as g:
        assert all(o.ok for o in await g.upload())
        assert await g.start()
        await g.wait_complete(g.flight_timeout_s())
        est = await g.drain()
        await g.finish()
    return g, est


@pytest.mark.slow
def test_cr_measures_every_explorer_stop_however_long_the_legs_take(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Explorer legs take ~1.7× the planned time: the ground ends the CR's hold only once both explorers
    have completed their last stop, so every stop has CR measurements; the CR is home long before its hold
    bound. Control: with the ground's release switched off and the bound at one predicted span (the old
    schedule), the CR leaves first and the last stops lose their CR measurements."""
    _slow_explorers(monkeypatch, 0.2)
    g, est = asyncio.run(_fly(with_free_ports("single-trf", tmp_path), tmp_path / "a"))
    (team,) = est.teams
    k = g.planned["alpha"]
    assert len(team.stops_used) == k and not team.missing_stops
    assert any("CR returning" in e.text for e in g.events)
    cr_label = next(label for label in g.vehicles if "/cr " in label)
    cr_mission = g.vehicles[cr_label].mission
    bound_track = g.missions.check.track_of(cr_mission).duration_s
    assert g.fleet.fakes[cr_label].flight.flight_time_s < bound_track - 10.0

    monkeypatch.setattr(builder, "CR_HOLD_FACTOR", 1.0)
    monkeypatch.setattr(InFlight, "release_if_done", lambda _self, _team: None)  # the link to the CR is lost
    # slower still: the CR goes on measuring through RTL_LOIT_TIME (5 s) over its point after its hold
    _slow_explorers(monkeypatch, 0.1)
    _, control = asyncio.run(_fly(with_free_ports("single-trf", tmp_path), tmp_path / "b"))
    (team,) = control.teams
    assert len(team.stops_used) < k or not math.isfinite(team.std_rad)


@pytest.mark.slow
def test_ground_says_which_vehicle_sends_no_telemetry(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A vehicle that ignores the requests (old firmware, a bad radio): named in the event log within the
    check period, and asked again."""
    from aoa_rescue.simulation.autopilot.telemetry import Telemetry

    deaf = {2}
    set_interval, data_stream = Telemetry.set_interval, Telemetry.request_data_stream

    def maybe_interval(self: Telemetry, msg_id: int, interval_us: float) -> int:
        return 0 if self.config.sysid in deaf else set_interval(self, msg_id, interval_us)

    def maybe_stream(self: Telemetry, msg: Message) -> None:
        if self.config.sysid not in deaf:
            data_stream(self, msg)

    monkeypatch.setattr(Telemetry, "set_interval", maybe_interval)
    monkeypatch.setattr(Telemetry, "request_data_stream", maybe_stream)

    async def main() -> list[str]:
        sc = load_scenario(with_free_ports("single-drf", tmp_path))
        async with Ground(
            prepare_operation(sc, tmp_path / "o"), tmp_path / "o", fleet=SimulatedFleet(sc), fresh=True
        ) as g:
            await asyncio.sleep(ground.TELEMETRY_CHECK_S + 2.5)
            return [e.text for e in g.events]

    texts = asyncio.run(main())
    said = [t for t in texts if "does not send" in t]
    assert said and all("sysid 2" in t for t in said), texts
    assert "GLOBAL_POSITION_INT" in said[0] and "MISSION_CURRENT" in said[0]


@pytest.mark.slow
def test_ground_asks_again_after_a_vehicle_reboot(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A reboot forgets what was asked (every stream back to 0): the ground notices the silence, names the
    vehicle, asks again, and the telemetry comes back (the onboard agents, which ask too, are kept quiet)."""
    from aoa_rescue.onboard.autopilot import Autopilot

    monkeypatch.setattr(Autopilot, "request_streams", lambda _self: None)

    async def main() -> tuple[list[str], float]:
        sc = load_scenario(with_free_ports("single-drf", tmp_path))
        async with Ground(
            prepare_operation(sc, tmp_path / "o"), tmp_path / "o", fleet=SimulatedFleet(sc), fresh=True
        ) as g:
            er = next(label for label in g.vehicles if "/er1 " in label)
            await asyncio.sleep(2.0)
            assert "GLOBAL_POSITION_INT" in g.vehicles[er].seen_s
            g.fleet.fakes[er].intervals.clear()  # the reboot
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            while not any("telemetry arriving" in e.text for e in g.events):
                assert loop.time() - t0 < 3 * ground.TELEMETRY_CHECK_S, [e.text for e in g.events]
                await asyncio.sleep(0.2)
            return [e.text for e in g.events], loop.time() - t0

    texts, took = asyncio.run(main())
    said = [t for t in texts if "does not send" in t]
    assert said and "er1" in said[0]
    assert took < 3 * ground.TELEMETRY_CHECK_S
