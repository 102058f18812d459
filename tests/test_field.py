"""The ground side in the field: no broker the drones can reach is refused, a vehicle that delivers nothing
is said while it flies and at the end, a drone away from its take-off point is not armed."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest

from aoa_rescue.bus.reporter import Reporter
from aoa_rescue.cli import main
from aoa_rescue.ground.events import EventLog
from aoa_rescue.ground.service import Ground, prepare_operation
from aoa_rescue.plan.scenario import load_scenario
from aoa_rescue.report import ToaReport
from aoa_rescue.simulation import fleet as simfleet
from aoa_rescue.simulation.fleet import SimulatedFleet

from .test_run import with_free_ports


def test_run_without_a_reachable_broker_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Real vehicles and no [bus].broker: the embedded broker would listen on 127.0.0.1, which no drone can
    reach; `run` refuses before touching a vehicle."""
    scenario = with_free_ports("single-drf", tmp_path)
    assert main(["run", str(scenario), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "names no broker" in err and "127.0.0.1" in err and "Traceback" not in err


@pytest.mark.slow
def test_a_vehicle_that_delivers_nothing_is_said_in_flight_and_fails_the_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """er1's sensor path is dead (nothing reaches the bus, so nothing says how many it made either): each of
    its stops is named in the event log while it flies, and the run ends INCOMPLETE with exit 1."""
    send = Reporter.send_numbered

    def dead_er1(self: Reporter, r: ToaReport) -> Any:
        return None if self.vehicle == "er1" else send(self, r)

    monkeypatch.setattr(Reporter, "send_numbered", dead_er1)
    said: list[str] = []
    log = EventLog.log

    def keep(self: EventLog, level: str, text: str, **kw: Any) -> None:
        said.append(text)
        log(self, level, text, **kw)

    monkeypatch.setattr(EventLog, "log", keep)
    scenario = with_free_ports("single-drf", tmp_path)
    assert main(["run", str(scenario), "--simulate", "--json", "--out", str(tmp_path / "o")]) == 1
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert doc["complete"] is False and doc["silent"] == ["alpha/er1"]
    assert "INCOMPLETE: alpha/er1 flew, and the ground received no report from it" in out.err
    stops = [t for t in said if "alpha/er1 (sysid 2): no reports for stop" in t]
    assert len(stops) >= 2 and "stop 1 " in stops[0]
    landed = [t for t in said if "landed and complete" in t]
    assert len(landed) == 2


def test_a_drone_away_from_its_takeoff_point_is_not_armed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """er1 stands 30 m from where its mission takes off: start is refused with the distance, nothing arms."""
    made = simfleet.FakeVehicleConfig

    def config(**kw: Any) -> Any:
        if kw["sysid"] == 2:
            kw["home_lat_deg"] += 30.0 / 111_320.0
        return made(**kw)

    monkeypatch.setattr(simfleet, "FakeVehicleConfig", config)

    async def run() -> tuple[bool, list[str], bool]:
        sc = load_scenario(with_free_ports("single-drf", tmp_path))
        async with Ground(
            prepare_operation(sc, tmp_path / "o"), tmp_path / "o", fleet=SimulatedFleet(sc), fresh=True
        ) as g:
            assert all(o.ok for o in await g.upload())
            started = await g.start()
            return started, [e.text for e in g.events], any(f.flight.armed for f in g.fleet.fakes.values())

    started, texts, armed = asyncio.run(run())
    assert not started and not armed
    refusal = [t for t in texts if "start refused" in t]
    assert len(refusal) == 1 and "alpha/er1 (sysid 2)" in refusal[0]
    assert "30." in refusal[0] and "m from its planned take-off point" in refusal[0]
    assert any("alpha/cr (sysid 1): take-off point 46." in t for t in texts)


def test_a_plan_for_another_place_is_not_uploaded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Issue 21 §7: a scenario with latitude and longitude swapped planned without a word, and only the
    take-off check at arming would have caught it. er1 reports a position 5 km from its planned take-off
    point (beyond the geofence): nothing is uploaded, and the refusal gives both positions."""
    made = simfleet.FakeVehicleConfig

    def config(**kw: Any) -> Any:
        if kw["sysid"] == 2:
            kw["home_lat_deg"] += 5000.0 / 111_320.0
        return made(**kw)

    monkeypatch.setattr(simfleet, "FakeVehicleConfig", config)

    async def run() -> list[Any]:
        sc = load_scenario(with_free_ports("single-drf", tmp_path))
        async with Ground(
            prepare_operation(sc, tmp_path / "o"), tmp_path / "o", fleet=SimulatedFleet(sc), fresh=True
        ) as g:
            loop = asyncio.get_running_loop()
            deadline = loop.time() + 20
            while any(d is None for d in g.commands.takeoff_offsets_m().values()):
                assert loop.time() < deadline, "no position from every vehicle"
                await asyncio.sleep(0.05)
            return await g.upload()

    outcomes = asyncio.run(run())
    assert outcomes and not any(o.ok for o in outcomes)
    er1 = next(o for o in outcomes if o.mission.vehicle == "er1")
    line = er1.line()
    assert line.startswith("alpha/er1 (sysid 2): FAILED: upload refused: it reports 46.5"), line
    assert "5.0 km from its planned take-off point 46." in line and "swapped" in line, line
    cr = next(o for o in outcomes if o.mission.vehicle == "cr")
    assert "another vehicle is not where the plan is" in cr.line()


def test_a_drone_whose_agent_cannot_measure_is_not_armed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 21 §1: er1's agent is up but its receiver is dead (it says so in its signed status): start
    is refused, naming er1 and the reason, and nothing arms; with ``--fly-without alpha/er1`` the same
    operation starts and says er1 flies without measuring."""
    from aoa_rescue.ground import commands
    from aoa_rescue.onboard.agent import Agent

    monkeypatch.setattr(commands, "AGENT_READY_TIMEOUT_S", 2.0)
    real = Agent.not_ready

    def dead_receiver(self: Agent) -> str | None:
        return "receiver: cannot open /dev/ttyUSB0" if self.cfg.vehicle.name == "er1" else real(self)

    monkeypatch.setattr(Agent, "not_ready", dead_receiver)

    async def run(without: frozenset[str], out: Path) -> tuple[bool, list[str], bool]:
        out.mkdir()
        sc = load_scenario(with_free_ports("single-drf", out))
        async with Ground(
            prepare_operation(sc, out / "o"),
            out / "o",
            fleet=SimulatedFleet(sc),
            fresh=True,
            fly_without=without,
        ) as g:
            assert all(o.ok for o in await g.upload())
            started = await g.start()
            armed = any(f.flight.armed for f in g.fleet.fakes.values())  # type: ignore[attr-defined]
            if started:
                await g.rtl()
            return started, [e.text for e in g.events], armed

    started, texts, armed = asyncio.run(run(frozenset(), tmp_path / "a"))
    assert not started and not armed
    refusal = [t for t in texts if "start refused" in t]
    assert len(refusal) == 1 and refusal[0].startswith("alpha/er1 (sysid 2): start refused")
    assert "receiver: cannot open /dev/ttyUSB0" in refusal[0] and "--fly-without alpha/er1" in refusal[0]
    started, texts, armed = asyncio.run(run(frozenset({"alpha/er1"}), tmp_path / "b"))
    assert started and armed
    assert any("alpha/er1 (sysid 2): flies without measuring (receiver" in t for t in texts)


def test_fly_without_names_a_vehicle_of_the_scenario(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A ``--fly-without`` that names no vehicle is one line and exit 2, before anything starts."""
    scenario = with_free_ports("single-drf", tmp_path)
    args = ["run", str(scenario), "--simulate", "--fly-without", "alpha/er9", "--out", str(tmp_path / "o")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "--fly-without 'alpha/er9': not a vehicle of the scenario" in err and "Traceback" not in err


def test_an_agent_with_another_mission_or_none_is_not_ready() -> None:
    """What the pre-flight check reads from the signed statuses: no status (an agent not started, or on
    another key), offline, not ready with its reason, ready with another mission than the one uploaded,
    and ready with the uploaded one."""
    import collections
    import os

    from aoa_rescue.bus.reporter import status_payload
    from aoa_rescue.bus.statuses import StatusBook
    from aoa_rescue.report import status_topic

    key, op = os.urandom(32), "20261217-120000-abcdef"
    book = StatusBook({"alpha": key}, False, collections.Counter(), lambda *_: None)
    who = ("alpha", "er1")
    topic = status_topic(op, *who)
    assert book.measuring(who, "3 stops aaa").startswith("no agent in this operation")

    def say(state: str, **health: str) -> None:
        book.take(topic, who, status_payload(state, 0, health, key=key, topic=topic), 100)

    say("online", measuring="no GNSS time", mission="3 stops aaa")
    assert book.measuring(who, "3 stops aaa") == "no GNSS time"
    say("online", measuring="ok", mission="3 stops bbb")
    assert (
        book.measuring(who, "3 stops aaa")
        == "its mission (3 stops bbb) is not the one uploaded (3 stops aaa)"
    )
    say("online", measuring="ok", mission="3 stops aaa")
    assert book.measuring(who, "3 stops aaa") == "ok"
    book.take(
        topic, who, status_payload("online", 0, {"measuring": "ok"}, key=os.urandom(32), topic=topic), 100
    )
    assert book.measuring(who, "3 stops aaa") == "ok"  # a status on another key changes nothing
    say("offline")
    assert book.measuring(who, "3 stops aaa") == "agent offline"


@pytest.mark.slow
def test_an_agent_says_what_it_does(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """Issue 21 §3: over SSH a pilot could not tell a working agent from a stuck one. Each agent logs the
    operation it joined, its counts every minute (here every 0.5 s) and a summary when it stops."""
    import logging

    from aoa_rescue.onboard import agent as agent_module

    monkeypatch.setattr(agent_module, "COUNTS_EVERY_S", 0.5)
    caplog.set_level(logging.INFO, logger="aoa_rescue.onboard.agent")

    async def run() -> str:
        sc = load_scenario(with_free_ports("single-drf", tmp_path))
        async with Ground(
            prepare_operation(sc, tmp_path / "o"), tmp_path / "o", fleet=SimulatedFleet(sc), fresh=True
        ) as g:
            loop = asyncio.get_running_loop()
            deadline = loop.time() + 20
            while caplog.text.count("in the outbox") < 2:  # one counts line from each of the two agents
                assert loop.time() < deadline, caplog.text
                await asyncio.sleep(0.1)
            return g.op

    op = asyncio.run(run())
    said = caplog.text
    assert said.count(f"joined operation {op}") == 2, said
    assert f"operation {op}: 0 measured, 0 in the outbox, 0 acknowledged by the broker, 0 waiting" in said
    assert said.count("stopping: operation") == 2, said
