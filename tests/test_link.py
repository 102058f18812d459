"""Mission protocol over loopback UDP against the fake vehicle, mostly on a virtual clock."""

from __future__ import annotations

import asyncio
import socket
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from aoa_rescue import vclock
from aoa_rescue.errors import EndpointError
from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.link.commands import VehicleControl
from aoa_rescue.link.errors import (
    CommandError,
    LinkError,
    LinkTimeoutError,
    MavMissionResult,
    MavResult,
    MissionAckError,
    describe,
)
from aoa_rescue.link.fleet import upload_all
from aoa_rescue.link.mission import MissionClient
from aoa_rescue.link.policy import TransferPolicy
from aoa_rescue.link.transport import MavEndpoint, load_signing_key, parse_endpoint
from aoa_rescue.plan.missions.items import Frame, MavCmd, Mission, MissionItem
from aoa_rescue.plan.missions.verify import download_difference, stored_hold_s, unchecked_firmware
from aoa_rescue.plan.scenario import Autopilot
from aoa_rescue.simulation.autopilot.fake import FakeVehicle
from aoa_rescue.simulation.autopilot.flight import FlightMode, MissionState
from aoa_rescue.simulation.autopilot.storage import kept_item

from .linkutil import example_missions, fake_for, free_udp_port

KEY = bytes(range(32))


def er1() -> Mission:
    return example_missions()[0].missions[1]


# The fake drops a fraction p of datagrams in each direction, so a round trip succeeds with (1 − p)². With the
# spec's 5 tries a step then fails with probability (1 − (1 − p)²)⁵: 3.5 % at p = 0.3; 15 tries: 4e-5.
LOSSY = TransferPolicy(retries=15)


@pytest.mark.parametrize(("loss", "policy"), [(0.0, TransferPolicy()), (0.2, LOSSY), (0.3, LOSSY)])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_upload_and_verify_under_loss(loss: float, policy: TransferPolicy, seed: int) -> None:
    """Random loss in both directions; bounded in (virtual) time."""
    m = er1()
    port = free_udp_port()

    async def main() -> tuple[float, int]:
        loop = asyncio.get_running_loop()
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}", loss=loss, seed=seed)) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}") as link,
        ):
            t0 = loop.time()
            got = await MissionClient(link, policy).upload_verified(m)
            assert len(got) == len(m.wire_items())
            assert v.mission.items[1:] == [kept_item(w.item, m.autopilot) for w in m.wire_items()[1:]]
            return loop.time() - t0, v.link.stats.dropped_in + v.link.stats.dropped_out

    elapsed, dropped = vclock.run(main())
    assert elapsed < 30.0
    assert (dropped > 0) == (loss > 0)


def test_three_vehicles_one_udp_port_concurrently() -> None:
    """The ground station listens on one port; three fakes write to it; uploads run side by side."""
    team = example_missions("demo")[0]
    port = free_udp_port()

    async def main() -> list[int]:
        async with MavEndpoint(f"udpin:127.0.0.1:{port}") as gcs:
            fakes = [
                FakeVehicle(fake_for(m, f"udpout:127.0.0.1:{port}", ready_after_s=0.0)) for m in team.missions
            ]
            for f in fakes:
                await f.__aenter__()
            try:
                await asyncio.sleep(1.5)  # heartbeats: the ground station learns each sender's address
                client = MissionClient(gcs)
                await asyncio.gather(*(client.upload_verified(m) for m in team.missions))
                return [len(f.mission.items) for f in fakes]
            finally:
                for f in fakes:
                    await f.__aexit__(None, None, None)

    counts = vclock.run(main())
    assert counts == [len(m.wire_items()) for m in team.missions]


def test_fleet_reports_one_line_per_vehicle_and_names_the_failure() -> None:
    team = example_missions()[0]
    ports = [free_udp_port() for _ in team.missions]

    async def main() -> list[str]:
        fakes = [
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{p}"))
            for m, p in zip(team.missions, ports, strict=True)
        ]
        for f in fakes[:2]:  # the third vehicle is not there
            await f.__aenter__()
        try:
            jobs = [(m, f"udpout:127.0.0.1:{p}") for m, p in zip(team.missions, ports, strict=True)]
            return [o.line() for o in await upload_all(jobs)]
        finally:
            for f in fakes[:2]:
                await f.__aexit__(None, None, None)

    lines = vclock.run(main())
    assert lines[0].startswith("alpha/cr (sysid 1): uploaded and verified, 4 items")
    assert lines[2] == (  # a vehicle that is not there: said as a link that brought nothing back
        "alpha/er2 (sysid 3): FAILED: mission upload to sysid 3: MISSION_COUNT timed out after 5 × 1.5 s"
        + NOTHING
    )


NOTHING = (
    "; nothing at all came back on this link: a wrong address or port, or a vehicle that takes only "
    "signed frames (--signing-key)"
)


def test_vehicle_that_never_answers_times_out_after_the_policy() -> None:
    port = free_udp_port()

    async def main() -> tuple[LinkTimeoutError, float]:
        loop = asyncio.get_running_loop()
        async with (
            FakeVehicle(fake_for(er1(), f"udpin:127.0.0.1:{port}")) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}") as link,
        ):
            v.answering = False
            t0 = loop.time()
            with pytest.raises(LinkTimeoutError) as info:
                await MissionClient(link).upload(v.sysid, er1().wire_items())
            return info.value, loop.time() - t0

    err, elapsed = vclock.run(main())
    assert str(err).startswith("mission upload to sysid 2: MISSION_COUNT timed out after 5 × 1.5 s")
    assert (err.sysid, err.stage, err.tries, err.timeout_s) == (2, "MISSION_COUNT", 5, 1.5)
    assert elapsed == pytest.approx(7.5, abs=0.01)


def test_vehicle_that_stops_answering_mid_upload() -> None:
    port = free_udp_port()

    async def main() -> tuple[str, float]:
        loop = asyncio.get_running_loop()
        async with (
            FakeVehicle(fake_for(er1(), f"udpin:127.0.0.1:{port}", ready_after_s=0.0)) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}") as link,
        ):

            def silence(msg: object) -> None:
                if getattr(msg, "get_type", lambda: "")() == "MISSION_ITEM_INT" and msg.seq == 2:  # type: ignore[attr-defined]
                    v.answering = False

            v.link.add_handler(silence)
            t0 = loop.time()
            with pytest.raises(LinkTimeoutError) as info:
                await MissionClient(link).upload(v.sysid, er1().wire_items())
            return str(info.value), loop.time() - t0

    text, elapsed = vclock.run(main())
    assert (
        text == "mission upload to sysid 2: MISSION_ITEM 3 timed out after 5 × 1.5 s"
    )  # its request for 3 was its last word
    assert elapsed == pytest.approx(7.5, abs=0.01)


def test_not_ready_ardupilot_is_retried_then_accepted() -> None:
    port = free_udp_port()

    async def main() -> float:
        loop = asyncio.get_running_loop()
        async with (
            FakeVehicle(fake_for(er1(), f"udpin:127.0.0.1:{port}", ready_after_s=2.4)),
            MavEndpoint(f"udpout:127.0.0.1:{port}") as link,
        ):
            t0 = loop.time()
            await MissionClient(link).upload_verified(er1())
            return loop.time() - t0

    assert 2.4 <= vclock.run(main()) < 5.0


def test_refusals_carry_the_mission_result() -> None:
    port = free_udp_port()
    m = er1()
    bad_frame = list(m.wire_items())
    bad_frame[3] = replace(
        bad_frame[3], item=replace(bad_frame[3].item, frame=int(Frame.MISSION))
    )  # a waypoint
    too_many = [m.wire_items()[1]] * 701

    async def main() -> list[MissionAckError]:
        out = []
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}", ready_after_s=0.0)),
            MavEndpoint(f"udpout:127.0.0.1:{port}") as link,
        ):
            client = MissionClient(link, TransferPolicy(not_ready_retries=1, not_ready_wait_s=0.1))
            for items in (bad_frame, too_many):
                with pytest.raises(MissionAckError) as info:
                    await client.upload(m.sysid, items)
                out.append(info.value)
        return out

    frame_err, space_err = vclock.run(main())
    assert frame_err.result == MavMissionResult.UNSUPPORTED_FRAME
    assert str(frame_err) == "mission upload to sysid 2: refused with MAV_MISSION_UNSUPPORTED_FRAME"
    assert space_err.result == MavMissionResult.NO_SPACE
    assert describe(MavMissionResult, 99) == "unknown result (99)"
    assert (
        str(MissionAckError("mission upload", 4, 99))
        == "mission upload to sysid 4: refused with unknown result (99)"
    )


def test_out_of_order_item_is_refused_with_invalid_sequence() -> None:
    port = free_udp_port()
    m = er1()

    async def main() -> int:
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}", ready_after_s=0.0)),
            MavEndpoint(f"udpout:127.0.0.1:{port}") as link,
        ):
            with link.expect(lambda msg: msg.get_type() in ("MISSION_REQUEST", "MISSION_ACK")) as q:
                link.send(link.mav.mission_count_encode(m.sysid, 1, 3, 0), m.sysid)
                first = await asyncio.wait_for(q.get(), 2)
                assert first.get_type() == "MISSION_REQUEST" and first.seq == 0
                it = m.wire_items()[1].item
                link.send(
                    link.mav.mission_item_int_encode(
                        m.sysid,
                        1,
                        2,
                        it.frame,
                        it.command,
                        0,
                        1,
                        it.param1,
                        it.param2,
                        it.param3,
                        it.param4,
                        it.lat_e7,
                        it.lon_e7,
                        it.alt_m,
                        0,
                    ),
                    m.sysid,
                )
                while True:
                    ack = await asyncio.wait_for(q.get(), 2)
                    if ack.get_type() == "MISSION_ACK":
                        return int(ack.type)

    assert vclock.run(main()) == MavMissionResult.INVALID_SEQUENCE


def test_px4_dialect_has_no_home_item() -> None:
    port = free_udp_port()
    m = replace(er1(), autopilot=Autopilot.PX4)

    async def main() -> list[MissionItem]:
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}")) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}") as link,
        ):
            got = await MissionClient(link).upload_verified(m)
            assert v.mission.items[0].command == MavCmd.NAV_TAKEOFF
            return got

    got = vclock.run(main())
    assert len(got) == len(m.items) and got[0].frame == Frame.GLOBAL_RELATIVE_ALT_INT


def test_ardupilot_download_returns_home_and_float_frames() -> None:
    port = free_udp_port()
    m = er1()

    async def main() -> list[MissionItem]:
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}", ready_after_s=0.0)),
            MavEndpoint(f"udpout:127.0.0.1:{port}") as link,
        ):
            client = MissionClient(link)
            await client.upload(m.sysid, m.wire_items())
            return await client.download(m.sysid)

    got = vclock.run(main())
    assert got[0].frame == Frame.GLOBAL and got[0].lat_e7 == m.home_lat_e7
    assert got[1].frame == Frame.GLOBAL_RELATIVE_ALT and got[-1].frame == 0  # RTL comes back in frame 0
    assert all(
        download_difference(w.item, g) is None for w, g in zip(m.wire_items()[1:], got[1:], strict=True)
    )


def test_the_verify_passes_an_exact_echo_and_known_storage_and_fails_a_different_flight() -> None:
    """Issue 22 §2: per field, the value as sent or as a vehicle is known to store it; anything the vehicle
    would fly differently fails (a moved waypoint, an altitude beyond a centimetre, a hold, a command)."""
    wp = MissionItem(
        MavCmd.NAV_WAYPOINT, Frame.GLOBAL_RELATIVE_ALT_INT, 24.28, 1.0, 0.0, float("nan"), 1, 2, 30.1
    )
    diff = download_difference
    assert diff(wp, wp) is None  # an exact echo (an independent vehicle that stores what it is sent)
    ardupilot = replace(
        wp, frame=Frame.GLOBAL_RELATIVE_ALT, param1=24.0, param2=0.0, param4=0.0, alt_m=30.099998
    )
    assert diff(wp, ardupilot) is None  # as ArduCopter gave it back (recorded)
    assert diff(wp, replace(wp, param2=0.0)) is None  # a dropped acceptance radius
    assert diff(wp, replace(wp, param4=0.0)) is None  # a dropped yaw
    assert diff(wp, replace(wp, lat_e7=3)) == "position (3, 2) ≠ (1, 2)"  # a moved waypoint
    assert diff(wp, replace(wp, alt_m=30.12)) == "alt_m 30.12 ≠ 30.1 (beyond a centimetre)"
    assert diff(wp, replace(wp, alt_m=30.105)) is None  # within the centimetre ArduPilot keeps
    assert diff(wp, replace(wp, param1=25.0)) == "param1 25.0 ≠ 24.28"  # another hold
    assert diff(wp, replace(wp, param1=0.0)) is not None
    assert diff(wp, replace(wp, param2=3.0)) is not None  # another radius
    assert diff(wp, replace(wp, command=MavCmd.NAV_LAND)) is not None
    assert diff(wp, replace(wp, frame=Frame.GLOBAL_INT)) is not None  # AMSL is not relative altitude
    yawed = replace(wp, param4=-90.0)
    assert diff(yawed, replace(yawed, param4=270.0)) is None  # PX4 wraps yaw to [0°, 360°)
    assert diff(yawed, replace(yawed, param4=90.0)) is not None
    to = MissionItem(
        MavCmd.NAV_TAKEOFF, Frame.GLOBAL_RELATIVE_ALT_INT, 0.0, 0.0, 0.0, float("nan"), 1, 2, 30.0
    )
    assert diff(to, replace(to, frame=Frame.GLOBAL_RELATIVE_ALT, param4=0.0)) is None
    speed = MissionItem(MavCmd.DO_CHANGE_SPEED, Frame.MISSION, 1.0, 5.0, 37.5, 0.0)
    assert diff(speed, replace(speed, frame=0)) is None  # no position: the frame is not flown
    assert diff(speed, replace(speed, param3=37.0)) is None  # older ArduPilot's int8_t throttle
    assert diff(speed, replace(speed, param2=4.0)) == "param2 4.0 ≠ 5.0"
    rtl = MissionItem(MavCmd.NAV_RETURN_TO_LAUNCH, Frame.MISSION)
    assert diff(rtl, replace(rtl, frame=0, param1=7.0)) is None  # RTL flies no parameter
    assert stored_hold_s(24.28, Autopilot.ARDUPILOT) == 24.0
    assert stored_hold_s(24.28, Autopilot.PX4) == pytest.approx(24.28)


def test_a_firmware_the_rules_were_not_checked_against_is_named() -> None:
    assert unchecked_firmware(Autopilot.ARDUPILOT, 0x04070000) is None  # the recorded ArduCopter
    text = unchecked_firmware(Autopilot.ARDUPILOT, 0x04030700)
    assert text is not None and text.startswith(
        "ardupilot 4.3: the verify's storage rules were checked against"
    )
    assert unchecked_firmware(Autopilot.PX4, 0x010F0000) is None


def test_signing_refuses_unsigned_and_accepts_signed() -> None:
    port = free_udp_port()
    m = er1()

    async def main() -> tuple[str, int]:
        async with FakeVehicle(
            fake_for(m, f"udpin:127.0.0.1:{port}", ready_after_s=0.0, signing_key=KEY)
        ) as v:
            async with MavEndpoint(f"udpout:127.0.0.1:{port}") as plain:
                with pytest.raises(LinkTimeoutError) as info:
                    await MissionClient(plain).upload(m.sysid, m.wire_items())
            # issue 21 §5: a key mismatch is said as one, not as a dead link
            assert "takes only signed frames (--signing-key)" in str(info.value)  # it answers nobody unsigned
            async with MavEndpoint(f"udpout:127.0.0.1:{port}", signing_key=bytes(32)) as wrong:
                with pytest.raises(LinkTimeoutError):
                    await MissionClient(wrong).upload(m.sysid, m.wire_items())
            async with MavEndpoint(f"udpout:127.0.0.1:{port}", signing_key=KEY) as signed:
                await MissionClient(signed).upload_verified(m)
            return str(info.value), v.link.stats.bad_signature

    text, bad = vclock.run(main())
    assert "MISSION_COUNT timed out" in text and bad >= 10


def test_a_signing_key_mismatch_is_said_as_one_not_as_a_dead_link() -> None:
    """Issue 21 §5: on real ArduCopter with another MAVLink key the error read ``MISSION_COUNT timed out
    after 5 × 1.5 s``, a dead link. A vehicle whose radio sends its (signed) frames to the ground: with
    another key they fail the check, with none they arrive signed; each timeout says which."""
    port = free_udp_port()
    m = er1()

    async def main() -> tuple[str, str]:
        async with (
            MavEndpoint(f"udpin:127.0.0.1:{port}", signing_key=bytes(32)) as wrong,
            FakeVehicle(fake_for(m, f"udpout:127.0.0.1:{port}", ready_after_s=0.0, signing_key=KEY)),
        ):
            with pytest.raises(LinkTimeoutError) as other:
                await MissionClient(wrong).upload(m.sysid, m.wire_items())
        port2 = free_udp_port()
        async with (
            MavEndpoint(f"udpin:127.0.0.1:{port2}") as plain,
            FakeVehicle(fake_for(m, f"udpout:127.0.0.1:{port2}", ready_after_s=0.0, signing_key=KEY)),
        ):
            with pytest.raises(LinkTimeoutError) as none:
                await MissionClient(plain).upload(m.sysid, m.wire_items())
        return str(other.value), str(none.value)

    other, none = vclock.run(main())
    assert "failed the signature check: the vehicle signs with another MAVLink key" in other, other
    assert "the vehicle signs its frames" in none and "--signing-key" in none, none


def test_signing_key_sources(tmp_path: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    p = tmp_path / "k"  # type: ignore[operator]
    p.write_text(KEY.hex() + "\n")
    assert load_signing_key(p) == KEY
    p.write_bytes(KEY)
    assert load_signing_key(p) == KEY
    p.write_text("short")
    with pytest.raises(LinkError, match="expected 32 raw bytes or 64 hex digits"):
        load_signing_key(p)
    monkeypatch.setenv("AOA_MAVLINK_KEY", KEY.hex())
    assert load_signing_key() == KEY
    monkeypatch.delenv("AOA_MAVLINK_KEY")
    assert load_signing_key() is None


@pytest.mark.slow  # the default tier keeps within its 5 minutes
def test_flight_reaches_every_item_in_order_and_hovers() -> None:
    """Upload, start; every item reached in order, as ArduCopter reports them (DO_CHANGE_SPEED included,
    RTL after landing and disarming); within the acceptance radius for the whole hold; after landing the
    vehicle is disarmed and still in AUTO with its mission complete."""
    m = er1()
    port = free_udp_port()

    async def main() -> tuple[list[int], list[tuple[float, float, float, int | None]], list[int]]:
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}", speedup=1.0)) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}") as link,
        ):
            track: list[tuple[float, float, float, int | None]] = []
            v.add_position_listener(lambda p: track.append((p.t_sim_s, p.lat_deg, p.lon_deg, p.hovering_seq)))
            await MissionClient(link).upload_verified(m)
            ctl = VehicleControl(link, m.sysid, m.autopilot)
            reached: list[int] = []
            await ctl.start_mission()

            async def follow() -> None:
                async for ev in ctl.progress():
                    if ev.kind == "reached":
                        reached.append(ev.seq)
                    if ev.kind == "current" and ev.mission_state == MissionState.COMPLETE:
                        return

            await asyncio.wait_for(follow(), 300)
            while v.flight.armed:
                await asyncio.sleep(1.0)
            assert v.flight.mode is FlightMode.AUTO and v.flight.state is MissionState.COMPLETE
            return reached, track, v.reached

    reached, track, vehicle_reached = vclock.run(main())
    every = [w.seq for w in m.wire_items() if w.seq > 0]
    assert reached == every and vehicle_reached == every
    for k, idx in enumerate(m.stop_items):
        seq = idx + 1
        it = m.items[idx]
        pts = [(lat, lon) for _, lat, lon, h in track if h == seq]
        times = [t for t, *_, h in track if h == seq]
        assert max(times) - min(times) >= it.param1 - 0.05, k
        e, n, _ = geodetic_to_enu(
            [p[0] for p in pts], [p[1] for p in pts], np.zeros(len(pts)), it.lat_deg, it.lon_deg
        )
        assert float(np.hypot(e, n).max()) <= it.param2


def test_commands_are_acknowledged_or_refused_with_the_result() -> None:
    port = free_udp_port()
    m = er1()

    async def main() -> CommandError:
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}")) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}") as link,
        ):
            ctl = VehicleControl(link, m.sysid, m.autopilot)
            with pytest.raises(CommandError) as info:
                await ctl.command("MISSION_START", 0, 0)  # no mission yet
            await asyncio.sleep(3.0)  # as ArduCopter, the fake arms only once it has a position (2.4 s)
            await ctl.set_mode("GUIDED")
            await ctl.arm()
            await ctl.command("NAV_TAKEOFF", 0, 0, 0, 0, 0, 0, 10.0)
            await asyncio.sleep(10.0)
            assert v.flight.pos_m[2] == pytest.approx(10.0)
            await ctl.hold()
            await ctl.rtl()
            await asyncio.sleep(10.0)  # home already: RTL_LOIT_TIME (5 s), then the slow final descent
            assert v.flight.armed and 0.0 < v.flight.pos_m[2] < 10.0
            await asyncio.sleep(25.0)  # 10 m at LAND_SPEED (0.5 m/s), then disarmed 2 s after touch-down
            assert not v.flight.armed and v.flight.landed
            return info.value

    err = vclock.run(main())
    assert (
        err.result == MavResult.DENIED and str(err) == "MAV_CMD_MISSION_START on sysid 2: MAV_RESULT_DENIED"
    )


def test_messages_for_other_systems_are_ignored() -> None:
    port = free_udp_port()

    async def main() -> None:
        async with (
            FakeVehicle(fake_for(er1(), f"udpin:127.0.0.1:{port}")),
            MavEndpoint(f"udpout:127.0.0.1:{port}") as link,
        ):
            with pytest.raises(LinkTimeoutError):
                await MissionClient(link, TransferPolicy(retries=2)).upload(9, er1().wire_items())

    vclock.run(main())


def test_endpoint_lifecycle() -> None:
    async def main() -> None:
        ep = MavEndpoint(f"udpin:127.0.0.1:{free_udp_port()}")
        ep.close()  # close before open: harmless
        with pytest.raises(LinkError, match="closed endpoints cannot be reopened"):
            await ep.open()
        ep2 = MavEndpoint(f"udpin:127.0.0.1:{free_udp_port()}")
        async with ep2:
            with pytest.raises(LinkError, match="already open"):
                await ep2.open()
        ep2.close()  # twice: harmless
        with pytest.raises(LinkError, match="not open"):
            ep2.send(ep2.mav.heartbeat_encode(6, 8, 0, 0, 0))
        busy = MavEndpoint(f"udpin:127.0.0.1:{free_udp_port()}")
        async with busy:
            clash = MavEndpoint(f"udpin:{busy.local_address[0]}:{busy.local_address[1]}")
            with pytest.raises(LinkError, match="cannot open"):
                await clash.open()

    vclock.run(main())
    with pytest.raises(EndpointError, match="expected udpin:HOST:PORT"):
        parse_endpoint("serial:/dev/ttyACM0")
    with pytest.raises(LinkError, match="loss must be"):
        MavEndpoint("udpin:127.0.0.1:1", loss=1.5)


def test_virtual_clock_really_is_virtual() -> None:
    async def main() -> float:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await asyncio.sleep(3600)
        return loop.time() - t0

    wall = time.monotonic()
    assert vclock.run(main()) == pytest.approx(3600)
    assert time.monotonic() - wall < 5


def test_an_arming_refusal_carries_the_autopilots_reason() -> None:
    """Before it has a position estimate the ArduPilot fake refuses to arm, as ArduCopter does: FAILED in the
    ACK and the reason in a STATUSTEXT, which the error carries. Once ready, arming works."""
    m = er1()
    port = free_udp_port()

    async def main() -> tuple[str, bool]:
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}", ready_after_s=20.0)) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}", heartbeat_s=1.0) as link,
        ):
            ctl = VehicleControl(link, m.sysid, m.autopilot)
            with pytest.raises(CommandError) as info:
                await ctl.arm()
            await asyncio.sleep(21.0)
            await ctl.arm()
            return str(info.value), v.flight.armed

    text, armed = vclock.run(main())
    assert (
        "MAV_CMD_ARM_DISARM on sysid 2: MAV_RESULT_FAILED (PreArm: Need Position Estimate)" in text and armed
    )


async def _scripted_upload(script: object, n: int = 3) -> tuple[list[tuple[float, int]], Exception | None]:
    """Upload ``n`` items of er1 to a scripted vehicle (a bare endpoint, sysid 2): ``script(vehicle, q, t0)``
    plays the vehicle's side. Returns the items the vehicle received (time since the start, seq) and the
    upload's exception, if any."""
    port = free_udp_port()
    items = er1().wire_items()[:n]
    got: list[tuple[float, int]] = []
    loop = asyncio.get_running_loop()
    async with (
        MavEndpoint(f"udpin:127.0.0.1:{port}", sysid=2, compid=1) as vehicle,
        MavEndpoint(f"udpout:127.0.0.1:{port}") as ground,
    ):
        vehicle.add_handler(
            lambda m: (
                got.append((loop.time() - t0, int(m.seq))) if m.get_type() == "MISSION_ITEM_INT" else None
            )
        )
        with vehicle.expect(lambda m: m.get_type() in ("MISSION_COUNT", "MISSION_ITEM_INT")) as q:
            t0 = loop.time()
            side = asyncio.ensure_future(script(vehicle, q))  # type: ignore[operator]
            error: Exception | None = None
            try:
                await MissionClient(ground).upload(2, items)
            except Exception as exc:  # the test inspects it
                error = exc
            side.cancel()
    return got, error


def _say(vehicle: MavEndpoint, kind: str, value: int) -> None:
    mav = vehicle.mav
    msg = (
        mav.mission_request_encode(255, 0, value, 0)
        if kind == "request"
        else mav.mission_ack_encode(255, 0, value, 0)
    )
    vehicle.send(msg, 255)


def test_the_vehicle_drives_the_upload_a_repeated_request_is_answered_at_once() -> None:
    """Issue 22 §4: a re-request (our item was lost) is answered at once, not after our own timer; our
    timer resends only after a quiet spell; ArduPilot's INVALID_SEQUENCE to a resend (it holds that item,
    its next request was lost) sends the next item unasked."""

    async def vehicle(v: MavEndpoint, q: asyncio.Queue[object]) -> None:
        await q.get()  # MISSION_COUNT
        _say(v, "request", 0)
        await q.get()  # item 0: "lost"
        await asyncio.sleep(0.01)
        _say(v, "request", 0)  # the vehicle's re-request
        await q.get()  # item 0 again: kept; the request for 1 is "lost"
        await q.get()  # our fallback resends 0 after the quiet spell
        _say(v, "ack", MavMissionResult.INVALID_SEQUENCE)
        await q.get()  # item 1, unasked
        _say(v, "request", 2)
        await q.get()
        _say(v, "ack", MavMissionResult.ACCEPTED)

    got, error = vclock.run(_scripted_upload(vehicle))
    assert error is None
    assert [s for _, s in got] == [0, 0, 0, 1, 2]
    assert got[1][0] - 0.01 == pytest.approx(got[0][0], abs=5e-3)  # the re-request answered at once
    quiet = got[2][0] - got[1][0]
    assert (
        0.04 < quiet <= 0.26
    )  # the fallback: four round trips (≥ 50 ms), 0.25 s at most before one is known
    assert got[3][0] - got[2][0] < 5e-3  # the next item, at once on INVALID_SEQUENCE


def test_a_lost_final_ack_answered_not_receiving_leaves_the_upload_to_the_verify() -> None:
    """ArduPilot, once it holds every item, answers a repeat of the last one with MAV_MISSION_ERROR (not
    receiving): its ACCEPTED was lost; the upload returns and the verify that follows decides. An ERROR
    before the last item is a refusal."""

    async def complete(v: MavEndpoint, q: asyncio.Queue[object]) -> None:
        await q.get()
        for seq in range(3):
            _say(v, "request", seq)
            await q.get()
        await q.get()  # our resend of item 2: the ACCEPTED was "lost"
        _say(v, "ack", MavMissionResult.ERROR)

    async def refusing(v: MavEndpoint, q: asyncio.Queue[object]) -> None:
        await q.get()
        _say(v, "request", 0)
        await q.get()
        _say(v, "ack", MavMissionResult.ERROR)

    got, error = vclock.run(_scripted_upload(complete))
    assert error is None and [s for _, s in got] == [0, 1, 2, 2]
    _, error = vclock.run(_scripted_upload(refusing))
    assert isinstance(error, MissionAckError) and error.result == MavMissionResult.ERROR


def test_the_fake_answers_out_of_turn_items_and_downloads_during_an_upload_as_arducopter() -> None:
    """As ArduCopter does (MissionItemProtocol; the recorded replace-in-auto): an item out of turn gets
    INVALID_SEQUENCE and the transfer goes on; a download during an upload is DENIED; the vehicle
    re-requests the awaited item 1 s after its last request."""
    m = er1()
    port = free_udp_port()

    async def main() -> tuple[list[tuple[str, int]], list[float]]:
        loop = asyncio.get_running_loop()
        heard: list[tuple[str, int]] = []
        requests: list[float] = []
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}", ready_after_s=0.0)) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}") as link,
        ):
            with link.expect(lambda x: x.get_type() in ("MISSION_REQUEST", "MISSION_ACK")) as q:
                link.send(link.mav.mission_count_encode(v.sysid, 1, 3, 0), v.sysid)
                for _ in range(3):  # the first request and two re-requests, 1 s apart
                    await asyncio.wait_for(q.get(), 2)
                    requests.append(loop.time())
                it = m.wire_items()[1].item
                link.send(link.mav.mission_item_int_encode(
                    v.sysid, 1, 1, it.frame, it.command, 0, 1, it.param1, it.param2, it.param3,
                    it.param4, it.lat_e7, it.lon_e7, it.alt_m, 0), v.sysid)  # fmt: skip
                r = await asyncio.wait_for(q.get(), 2)
                heard.append((r.get_type(), int(r.type)))
                t0 = loop.time()
                with pytest.raises(MissionAckError) as info:  # refused at once, not timed out
                    await MissionClient(link).download(v.sysid)
                heard.append(("download", int(info.value.result)))
                assert loop.time() - t0 < 0.1
            assert v.mission._upload is not None  # still receiving
        return heard, requests

    heard, requests = vclock.run(main())
    assert heard == [
        ("MISSION_ACK", MavMissionResult.INVALID_SEQUENCE),
        ("download", MavMissionResult.DENIED),
    ]
    assert np.diff(requests) == pytest.approx([1.0, 1.0], abs=0.02)


def test_a_burst_while_the_loop_is_busy_waits_in_the_kernel_not_dropped() -> None:
    """2,000 position datagrams arrive while the event loop is busy (a starved machine, a 60× simulation's
    telemetry): all are read afterwards. With Linux's default 208 KiB receive buffer about 170 small
    datagrams fit, and a hover's edge samples were lost (``RCVBUF_BYTES``)."""
    try:
        rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    except OSError:
        pytest.skip("no /proc/sys/net/core/rmem_max: not Linux")
    if rmem_max < 2 * 1024 * 1024:
        pytest.skip(f"net.core.rmem_max is {rmem_max} B here: the kernel caps the buffer below the burst")
    n = 2000

    async def main() -> int:
        async with MavEndpoint(f"udpin:127.0.0.1:{free_udp_port()}") as ep:
            mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                for k in range(n):  # the loop cannot read meanwhile: this coroutine does not yield
                    msg = mav.global_position_int_encode(k, 465190000, 65668000, 30000, 30000, 0, 0, 0, 0)
                    s.sendto(msg.pack(mav), ep.local_address)
            deadline = time.monotonic() + 10.0
            while ep.stats.received < n and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            return ep.stats.received

    assert asyncio.run(main()) == n
