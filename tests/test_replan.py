"""A mission replaced in flight, as each autopilot does it (the fake vehicle, over MAVLink, on a virtual
clock): ArduPilot keeps the current item's index and restarts it only if it changed; PX4 continues from
the item flagged current in the upload; a refused upload leaves the old plan flying."""

from __future__ import annotations

import asyncio
from dataclasses import replace

import numpy as np
import pytest

from aoa_rescue import vclock
from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu
from aoa_rescue.link.commands import VehicleControl
from aoa_rescue.link.errors import LinkError
from aoa_rescue.link.mission import MissionClient
from aoa_rescue.link.transport import MavEndpoint
from aoa_rescue.plan.missions.items import Mission, e7
from aoa_rescue.plan.scenario import Autopilot
from aoa_rescue.simulation.autopilot.fake import FakeVehicle

from .linkutil import example_missions, fake_for, free_udp_port


def _er1(autopilot: Autopilot) -> Mission:
    m = next(x for x in example_missions()[0].missions if x.vehicle == "er1")
    return replace(m, autopilot=autopilot)


def _moved(m: Mission, stop: int, east_m: float) -> Mission:
    """The same mission with stop ``stop``'s hover ``east_m`` further east."""
    idx = m.stop_items[stop]
    it = m.items[idx]
    lat, lon, _ = enu_to_geodetic(east_m, 0.0, 0.0, it.lat_deg, it.lon_deg)
    items = list(m.items)
    items[idx] = replace(it, lat_e7=e7(float(lat)), lon_e7=e7(float(lon)))
    return replace(m, items=tuple(items))


async def _flying_to(v: FakeVehicle, seq: int) -> None:
    while v.flight.current_seq != seq:
        await asyncio.sleep(0.2)


def _run(autopilot: Autopilot, change_current: bool, flag: int | None = None) -> dict[str, object]:
    port = free_udp_port()
    m = _er1(autopilot)
    stop2, stop3 = m.stop_seqs()[1], m.stop_seqs()[2]

    async def main() -> dict[str, object]:
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}", ready_after_s=0.0, speedup=1.0)) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}", heartbeat_s=1.0) as link,
        ):
            client = MissionClient(link)
            await client.upload_verified(m)
            await VehicleControl(link, m.sysid, m.autopilot).start_mission()
            await _flying_to(v, stop2)
            await asyncio.sleep(1.0)  # on the leg to stop 2
            new = _moved(_moved(m, 2, 20.0), 1, 15.0) if change_current else _moved(m, 2, 20.0)
            texts: list[str] = []
            with link.expect(lambda x: x.get_type() == "STATUSTEXT") as q:
                await client.upload_verified(new, current_seq=stop2 if flag is None else flag)
                await asyncio.sleep(0.5)
                while not q.empty():
                    texts.append(str(q.get_nowait().text))
            after = v.flight.current_seq
            target = np.array(v.flight._targets[after][:2])
            await _flying_to(v, stop3)
            await asyncio.sleep(0.1)
            t3 = np.array(v.flight._targets[stop3][:2])
            return {
                "after": after,
                "texts": texts,
                "target": target,
                "t3": t3,
                "stop2": stop2,
                "m": m,
                "new": new,
            }

    return vclock.run(main())


def _en(m: Mission, stop: int) -> np.ndarray:
    it = m.items[m.stop_items[stop]]
    e, n, _ = geodetic_to_enu(it.lat_deg, it.lon_deg, 0.0, m.home_lat_e7 / 1e7, m.home_lon_e7 / 1e7)
    return np.array([float(e), float(n)])


def test_ardupilot_keeps_flying_an_unchanged_current_item_and_takes_the_new_later_stops() -> None:
    """As recorded (replace-in-auto): ArduCopter says it restarted the current command once per item
    written, even when that item is unchanged; a leg to an unchanged waypoint flies on."""
    r = _run(Autopilot.ARDUPILOT, change_current=False)
    n = len(r["new"].wire_items()) - 1  # type: ignore[attr-defined]
    assert r["after"] == r["stop2"] and r["texts"] == ["Auto mission changed, restarted command"] * n
    assert np.allclose(r["target"], _en(r["m"], 1), atol=0.05)  # type: ignore[arg-type]
    assert np.allclose(r["t3"], _en(r["new"], 2), atol=0.05)  # type: ignore[arg-type]


def test_ardupilot_restarts_a_changed_current_item_and_says_so() -> None:
    r = _run(Autopilot.ARDUPILOT, change_current=True)
    assert r["after"] == r["stop2"]
    assert "Auto mission changed, restarted command" in r["texts"]  # type: ignore[operator]
    assert np.allclose(r["target"], _en(r["new"], 1), atol=0.05)  # type: ignore[arg-type]


def test_px4_continues_from_the_item_flagged_current() -> None:
    r = _run(Autopilot.PX4, change_current=True)
    assert r["after"] == r["stop2"] and r["texts"] == []
    assert np.allclose(r["target"], _en(r["new"], 1), atol=0.05)  # type: ignore[arg-type]
    assert np.allclose(r["t3"], _en(r["new"], 2), atol=0.05)  # type: ignore[arg-type]


@pytest.mark.slow  # the default tier keeps within its 5 minutes
def test_px4_flagged_at_the_take_off_would_fly_the_mission_again() -> None:
    """Why the ground flags the current item: PX4 jumps to whatever is flagged (here the take-off)."""
    m = _er1(Autopilot.PX4)
    r = _run(Autopilot.PX4, change_current=False, flag=0)
    assert r["after"] <= m.stop_seqs()[0] < m.stop_seqs()[1]  # type: ignore[operator]  # back to the start


@pytest.mark.parametrize(
    "autopilot", [Autopilot.ARDUPILOT, pytest.param(Autopilot.PX4, marks=pytest.mark.slow)]
)
def test_a_refused_upload_leaves_the_old_plan_flying(autopilot: Autopilot) -> None:
    port = free_udp_port()
    m = _er1(autopilot)

    async def main() -> tuple[int, int, np.ndarray, np.ndarray]:
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}", ready_after_s=0.0)) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}", heartbeat_s=1.0) as link,
        ):
            client = MissionClient(link)
            await client.upload_verified(m)
            await VehicleControl(link, m.sysid, m.autopilot).start_mission()
            await _flying_to(v, m.stop_seqs()[1])
            before = v.flight.current_seq
            huge = replace(m, items=m.items * 200)  # more than the autopilot can store: NO_SPACE
            with pytest.raises(LinkError):
                await client.upload(m.sysid, huge.wire_items(current_seq=before))
            t3 = np.array(v.flight._targets[m.stop_seqs()[2]][:2])
            await _flying_to(v, m.stop_seqs()[2])
            return before, v.flight.current_seq, t3, _en(m, 2)

    before, later, t3, want = vclock.run(main())
    assert later == before + 1  # flew on to the next item of the old plan
    assert np.allclose(t3, want, atol=0.05)


@pytest.mark.slow  # the default tier keeps within its 5 minutes
def test_an_upload_during_a_hover_restarts_its_hold_as_arducopter_does() -> None:
    """ArduCopter restarts the command it flies on every upload in AUTO: an upload that lands in a hover
    begins the hold again (the hover lasts longer; the measurement loses nothing)."""
    port = free_udp_port()
    m = _er1(Autopilot.ARDUPILOT)
    stop2 = m.stop_seqs()[1]
    hold_s = m.items[m.stop_items[1]].param1

    async def main() -> float:
        loop = asyncio.get_running_loop()
        async with (
            FakeVehicle(fake_for(m, f"udpin:127.0.0.1:{port}", ready_after_s=0.0, speedup=1.0)) as v,
            MavEndpoint(f"udpout:127.0.0.1:{port}", heartbeat_s=1.0) as link,
        ):
            client = MissionClient(link)
            await client.upload_verified(m)
            await VehicleControl(link, m.sysid, m.autopilot).start_mission()
            await _flying_to(v, stop2)
            while v.flight._hold_left_s is None:  # arrived: the hold runs
                await asyncio.sleep(0.05)
            await asyncio.sleep(hold_s / 2)
            await client.upload(m.sysid, m.wire_items())  # the same mission again
            uploaded = loop.time()
            while v.flight.current_seq == stop2:
                await asyncio.sleep(0.05)
            return loop.time() - uploaded

    assert hold_s >= 2.0
    assert vclock.run(main()) == pytest.approx(hold_s, abs=0.2)  # the whole hold again, not its second half
