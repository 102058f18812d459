"""The operator console, headless (textual's pilot), attached to a simulated operation."""

from __future__ import annotations

import asyncio
import json
import re
import time
from pathlib import Path

import aiohttp
import pytest
from textual.widgets import DataTable, RichLog, Static

from aoa_rescue.console.app import Confirm, ConsoleApp
from aoa_rescue.ground.service import Ground, prepare_operation
from aoa_rescue.plan.scenario import load_scenario
from aoa_rescue.simulation.fleet import SimulatedFleet
from aoa_rescue.web.server import WebConfig

from .linkutil import ROOT, free_udp_port


def scenario_file(name: str, tmp_path: Path) -> Path:
    text = (ROOT / "missions" / f"{name}.toml").read_text()
    text = re.sub(r"udpout:127\.0\.0\.1:\d+", lambda _m: f"udpout:127.0.0.1:{free_udp_port()}", text)
    p = tmp_path / f"{name}.toml"
    p.write_text(text)
    return p


def events(app: ConsoleApp) -> list[str]:
    assert app.ground is not None
    return [e.text for e in app.ground.events]


def events_text(app: ConsoleApp) -> str:
    return " | ".join(str(line.text) for line in app.query_one("#events", RichLog).lines)


async def until(pilot: object, cond: object, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():  # type: ignore[operator]
        assert time.monotonic() < deadline, "condition not met in time"
        await pilot.pause(0.05)  # type: ignore[attr-defined]


@pytest.mark.slow
async def test_console_runs_the_demo_from_the_keyboard(tmp_path: Path) -> None:
    # at the demo's 10×: vehicles started a moment apart on a loaded machine stay together, because the
    # ground ends each CR's hold only once its explorers are done
    path = scenario_file("demo", tmp_path)
    s = load_scenario(path)
    out = tmp_path / "out"
    app = ConsoleApp(lambda: Ground(prepare_operation(s, out), out, fleet=SimulatedFleet(s)))
    async with app.run_test(size=(80, 24)) as pilot:
        await asyncio.wait_for(app.wait_ready(), 30)
        g = app.ground
        assert g is not None
        table = app.query_one("#vehicles", DataTable)
        # before the upload each agent holds an empty mission: the agent column says so (issue 21 §1)
        assert str(table.get_cell("alpha/er1 (sysid 2)", "agent")) in ("nomis", "none", "join?")
        await pilot.press("u")
        await until(pilot, lambda: all(v.uploaded for v in g.vehicles.values()))
        # once each agent has downloaded the uploaded mission, every row says ok
        await until(pilot, lambda: all(str(table.get_cell(lb, "agent")) == "ok" for lb in g.vehicles), 30)
        await pilot.press("s")
        await pilot.press("y")  # "Arm and launch ALL vehicles?"
        await until(pilot, lambda: any(v.armed for v in g.vehicles.values()), 60)

        # flying: an upload would replace the missions in flight, quitting would leave them flying: both ask
        def uploads_said() -> int:  # the upload action's per-vehicle lines (a re-plan says "re-planned")
            return sum(bool(re.match(r"\w+/\w+ \(sysid \d+\): upload", e)) for e in events(app))

        uploads = uploads_said()
        for key in ("u", "q"):
            await pilot.press(key)
            await until(pilot, lambda: isinstance(app.screen, Confirm), 5)
            assert "airborne" in app.screen.question  # type: ignore[attr-defined]
            await pilot.press("n")
            await until(pilot, lambda: not isinstance(app.screen, Confirm), 5)
        assert app.is_running and uploads_said() == uploads == 9
        await until(pilot, g.complete, 130)  # about 20 s alone at 10×; a loaded CI machine slows it
        await g.drain()
        await until(pilot, lambda: "fix 46.52" in str(app.query_one("#estimate", Static).render()), 10)
        text = str(app.query_one("#estimate", Static).render())
        # alpha flies adaptively (missions/demo.toml) and ends measuring on its target after 2 or 3 stops
        # (with what an explorer had begun of the next one when the command reached it, under load)
        for t, stops in (("alpha", "[234]/[234]"), ("bravo", "4/4"), ("charlie", "4/4")):
            assert re.search(rf"{t}\s+\d+\.\d\d°±0\.\d\d {stops}", text), (
                text,
                g.collector and g.collector.counts,
            )
        assert "fix 46.52" in text and "you→fix" in text and " plan " in text
        assert re.search(r" σ    (\d\.\d\d ){3}\d\.\d\d", text), text  # σ after each of the 4 stops
        # the next team's site, on top of the panel: n accepts it (its files beside the missions)
        await until(pilot, lambda: "next team" in str(app.query_one("#estimate", Static).render()), 15)
        assert "n accept · d dismiss" in str(app.query_one("#estimate", Static).render())
        await pilot.press("n")
        await until(pilot, lambda: (out / "dispatch-teams.toml").is_file(), 15)
        assert any(e.startswith("accepted: next team's site") for e in events(app))
        await pilot.press("m")
        await until(pilot, lambda: "X fix" in str(app.query_one("#estimate", Static).render()), 5)
        shown = str(app.query_one("#estimate", Static).render())
        assert "X fix" in shown and "compass" in shown and "A" in shown
        assert "+ CR, 1/2 ER stops, * bearing" in shown and "*" in shown.split("alpha:")[0]
        await pilot.press("m")
        assert table.row_count == 9
        per_stop = str(table.get_cell("bravo/er1 (sysid 5)", "rep"))
        assert re.fullmatch(r"[1-9]{4}", per_stop), per_stop  # one digit per stop, none missing
        # the vehicle says it made 5 more reports than arrived: the cell says so, in red
        assert g.collector is not None
        made = next(x for x in g.gaps() if x.vehicle == "er1" and x.team == "bravo").announced
        g.collector.announced_seq[("bravo", "er1")] = made + 5
        await until(pilot, lambda: str(table.get_cell("bravo/er1 (sysid 5)", "rep")).endswith("-5"), 5)
        # RTL asks first: "n" cancels, "y" sends it
        await pilot.press("r")
        assert isinstance(app.screen, Confirm)
        await pilot.press("n")
        await until(pilot, lambda: not isinstance(app.screen, Confirm), 5)  # the "no" has been taken
        assert not any("return to launch" in e for e in events(app))
        await pilot.press("r")
        await pilot.press("y")
        await until(pilot, lambda: any(e == "return to launch: all 9 vehicles" for e in events(app)))
        await pilot.press("h")
        await pilot.press("escape")
        await pilot.press("x")
        await until(pilot, lambda: (out / "operation.geojson").exists())
        doc = json.loads((out / "operation.geojson").read_text())
        fix = next(f for f in doc["features"] if f["properties"]["kind"] == "fix")
        lon, lat = fix["geometry"]["coordinates"]
        assert abs(lat - 46.5223) < 0.001 and abs(lon - 6.5701) < 0.001
        assert sum(f["properties"]["kind"] == "wedge" for f in doc["features"]) == 3
        log = app.query_one("#events", RichLog)
        assert len(log.lines) > 5
        app.save_screenshot(str(tmp_path / "console.svg"))
    final = (tmp_path / "console.svg").read_text()
    assert "alpha" in final and "fix" in final


@pytest.mark.slow
async def test_a_vehicle_going_offline_is_highlighted_within_two_heartbeats(tmp_path: Path) -> None:
    s = load_scenario(scenario_file("single-trf", tmp_path))
    app = ConsoleApp(
        lambda: Ground(prepare_operation(s, tmp_path / "out"), tmp_path / "out", fleet=SimulatedFleet(s))
    )
    async with app.run_test(size=(80, 24)) as pilot:
        await asyncio.wait_for(app.wait_ready(), 30)
        g = app.ground
        assert g is not None
        await until(pilot, lambda: all(v.last_heartbeat_s is not None for v in g.vehicles.values()), 10)
        fake = g.fleet.fakes["alpha/er2 (sysid 3)"]
        fake.answering = False
        t0 = time.monotonic()
        table = app.query_one("#vehicles", DataTable)

        def highlighted() -> bool:
            return "LOST" in str(table.get_cell("alpha/er2 (sysid 3)", "link"))

        await until(pilot, highlighted, 5)
        # by design within 2.25 s (1.5 s of silence, the 0.5 s watch, the 0.25 s refresh); the allowance
        # is for a loaded machine, where the event loop wakes late
        assert time.monotonic() - t0 <= 2.25 + 1.75
        await until(pilot, lambda: any("alpha/er2 (sysid 3): no heartbeat" in e for e in events(app)), 3)
        assert "LOST" not in str(table.get_cell("alpha/er1 (sysid 2)", "link"))
        fake.answering = True
        await until(pilot, lambda: not highlighted(), 5)
        # the alarm is withdrawn in the same log, saying how long the link was gone
        await until(pilot, lambda: any(
            e.startswith("withdrawn: alpha/er2 (sysid 3): no heartbeat") and "heard again after" in e
            for e in events(app)), 5)  # fmt: skip


@pytest.mark.slow
async def test_console_shows_a_start_up_error_instead_of_a_traceback(tmp_path: Path) -> None:
    s = load_scenario(scenario_file("single-trf", tmp_path))
    app = ConsoleApp(
        lambda: Ground(
            prepare_operation(s, tmp_path / "out"),
            tmp_path / "out",
            fleet=SimulatedFleet(s),
            broker="mqtt://127.0.0.1:1",
        )
    )
    async with app.run_test(size=(80, 24)) as pilot:
        await asyncio.wait_for(app.wait_ready(), 30)
        await until(
            pilot,
            lambda: "cannot start: broker mqtt://127.0.0.1:1: not reachable within 10 s" in events_text(app),
            5,
        )


@pytest.mark.slow
async def test_console_attaches_to_a_run_and_survives_a_restart(tmp_path: Path) -> None:
    """`aoa-rescue run` drives the operation; the console watches it (store, bus, telemetry), read-only;
    a console started after the run still shows the final picture from the store."""
    import subprocess
    import sys

    from .brokers import MOSQUITTO, Mosquitto

    if MOSQUITTO is None:
        pytest.skip("mosquitto not installed")
    broker = Mosquitto(tmp_path)
    broker.start()
    try:
        text = scenario_file("single-trf", tmp_path).read_text().replace("speedup = 50", "speedup = 8")
        text = text.replace(
            "[simulation]", f'[bus]\nbroker = "mqtt://127.0.0.1:{broker.port}"\n\n[simulation]'
        )
        path = tmp_path / "attach.toml"
        path.write_text(text)
        out = tmp_path / "out"
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "aoa_rescue.cli",
                "run",
                str(path),
                "--simulate",
                "--json",
                "--out",
                str(out),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        s = load_scenario(path)
        app = ConsoleApp(
            lambda: Ground(prepare_operation(s, out, write=False), out, attach=True), web=WebConfig(port=0)
        )
        async with app.run_test(size=(80, 24)) as pilot:
            await asyncio.wait_for(app.wait_ready(), 30)
            g = app.ground
            assert g is not None, events_text(app)
            assert app.page is not None  # the map page of the attached console: no actions, refused
            async with aiohttp.ClientSession() as http:
                async with http.get(app.page.origin + "/api/state") as r:
                    st = await r.json()
                    assert st["read_only"] is True and st["actions"] == []
                async with http.post(app.page.origin + "/api/action/rtl", json={"confirm": True}) as r:
                    assert r.status == 403 and "read-only" in (await r.json())["error"]
            await until(pilot, lambda: all(v.last_heartbeat_s is not None for v in g.vehicles.values()), 30)
            # a second *driving* ground station on the same operation (a console without --attach) is refused
            from aoa_rescue.bus.collector import GroundConflictError

            with pytest.raises(GroundConflictError, match="is already driven by a ground station"):
                async with Ground(prepare_operation(s, out), out):
                    pass
            await until(pilot, lambda: proc.poll() is not None, 90)
            assert proc.returncode == 0, proc.stderr.read() if proc.stderr else ""
            await until(
                pilot,
                lambda: g.estimate is not None and len(g.estimate.teams[0].stops_used) == g.planned["alpha"],
                10,
            )
            await pilot.press("u")
            await until(pilot, lambda: any("read-only" in e for e in events(app)), 5)
        final = json.loads(proc.stdout.read() if proc.stdout else "{}")
        bearing = final["teams"][0]["bearing_deg"]
        # a new console after the run: the picture comes back from the store
        again = ConsoleApp(lambda: Ground(prepare_operation(s, out, write=False), out, attach=True))
        async with again.run_test(size=(80, 24)) as pilot:
            await asyncio.wait_for(again.wait_ready(), 30)
            g2 = again.ground
            assert g2 is not None
            await until(pilot, lambda: g2.estimate is not None, 10)
            assert g2.estimate is not None
            assert len(g2.estimate.teams[0].stops_used) == g2.planned["alpha"]
            assert abs(g2.estimate.teams[0].bearing_deg - bearing) < 1e-3
    finally:
        broker.stop()


async def test_a_safety_refusal_is_shown_in_the_event_log(tmp_path: Path) -> None:
    path = scenario_file("single-trf", tmp_path)
    path.write_text(path.read_text().replace("altitude_m = 30", "altitude_m = 130"))
    s = load_scenario(path)
    app = ConsoleApp(
        lambda: Ground(prepare_operation(s, tmp_path / "out"), tmp_path / "out", fleet=SimulatedFleet(s))
    )
    async with app.run_test(size=(80, 24)) as pilot:
        await asyncio.wait_for(app.wait_ready(), 30)
        want = "cannot start: safety: alpha/er1 (sysid 2) item 1: altitude 130 m (max_altitude_m = 120)"
        # the log wraps long lines: read it joined
        await until(
            pilot,
            lambda: want in "".join(str(line.text) for line in app.query_one("#events", RichLog).lines),
            5,
        )


@pytest.mark.slow
async def test_start_is_refused_without_a_verified_upload(tmp_path: Path) -> None:
    s = load_scenario(scenario_file("single-trf", tmp_path))
    app = ConsoleApp(
        lambda: Ground(prepare_operation(s, tmp_path / "out"), tmp_path / "out", fleet=SimulatedFleet(s))
    )
    async with app.run_test(size=(80, 24)) as pilot:
        await asyncio.wait_for(app.wait_ready(), 30)
        g = app.ground
        assert g is not None
        await pilot.press("s")
        await until(pilot, lambda: isinstance(app.screen, Confirm), 5)
        await pilot.press("n")  # a "no" launches nothing and says nothing
        await until(pilot, lambda: not isinstance(app.screen, Confirm), 5)  # the "no" has been taken
        assert not any(e.startswith("start") for e in events(app))
        await pilot.press("s")
        await pilot.press("y")
        await until(
            pilot, lambda: any(e.startswith("start refused: no verified upload") for e in events(app)), 10
        )
        assert not any(f.flight.armed for f in g.fleet.fakes.values())


@pytest.mark.slow
async def test_a_simulation_never_resumes_an_unfinished_store(tmp_path: Path) -> None:
    """A simulated console killed mid-operation leaves an unfinished store; the next simulated one on the
    same directory starts a new operation (its fake vehicles start on the ground again, its clock at
    pulse 0, which would collide with the stored pulses) and keeps the old store aside."""
    path = scenario_file("single-trf", tmp_path)
    s = load_scenario(path)
    out = tmp_path / "out"
    async with Ground(prepare_operation(s, out), out, fleet=SimulatedFleet(s)) as g:
        first = g.op
        assert g.state.store is not None
        g.state.store.add_rejection("t", "malformed", "something heard", b"x")  # not empty: kept aside
    async with Ground(prepare_operation(s, out), out, fleet=SimulatedFleet(s)) as g2:
        assert g2.op != first
        assert any(e.text.startswith("previous operation kept as operation-") for e in g2.events)
        assert g2.collector is not None and g2.collector.counts["resumed"] == 0
    assert len(list(out.glob("operation-*.db"))) == 1
