"""`aoa-rescue run --simulate`: the whole chain on loopback (fake vehicles, embedded broker, SQLite), and replay."""

from __future__ import annotations

import asyncio
import json
import re
from pathlib import Path
from typing import Any

import pytest

from aoa_rescue.cli import main

from .linkutil import ROOT, free_udp_port


def with_free_ports(name: str, tmp_path: Path) -> Path:
    text = (ROOT / "missions" / f"{name}.toml").read_text()
    text = re.sub(r"udpout:127\.0\.0\.1:\d+", lambda _m: f"udpout:127.0.0.1:{free_udp_port()}", text)
    p = tmp_path / f"{name}.toml"
    p.write_text(text)
    return p


def test_demo_end_to_end_json_and_replay(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scenario = with_free_ports("demo", tmp_path)
    assert main(["run", str(scenario), "--simulate", "--json", "--out", str(tmp_path / "out")]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [t["name"] for t in doc["teams"]] == ["alpha", "bravo", "charlie"]
    # alpha flies adaptively: a re-plan toward its estimate is designed after each stop and uploaded, or
    # said to be dropped when its upload would come too late (a loaded machine: two CPU hogs did that)
    assert any(d.startswith("alpha: re-planned ") or "re-plan after stop" in d for d in doc["decisions"]), (
        doc["decisions"]
    )
    # the rule is applied after every stop; whether it ends alpha's measuring early depends on what the
    # re-plans could do in time (on a loaded machine an upload can come too late and is dropped)
    assert any(d.startswith("alpha: 95 % interval ±") for d in doc["decisions"]), doc["decisions"]
    for t in doc["teams"]:
        # alpha: the stops until its target was met, and what an explorer had begun of the next one by
        # the time the command to return reached it (on a loaded machine)
        assert 2 <= t["stops_used"] <= 4 if t["name"] == "alpha" else t["stops_used"] == 4, t
        assert t["std_deg"] < 0.5
        assert abs(t["error_sigma"]) < 4.0  # one run: within 4 σ (calibration is tested in test_fusion)
        lo, hi = t["ci95_deg"]
        assert (hi - lo) % 360 == pytest.approx(2 * 1.959964 * t["std_deg"], abs=1e-3)
    assert doc["fix"]["error_m"] < 10.0 and doc["fix"]["ellipse"]["semi_major_m"] > 0
    assert doc["reports"]["accepted"] > 150
    assert main(["replay", str(tmp_path / "out" / "operation.db")]) == 0
    assert "replay matches the recorded estimates and decisions" in capsys.readouterr().out


@pytest.mark.slow
def test_run_table_output_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scenario = with_free_ports("single-drf", tmp_path)
    assert main(["run", str(scenario), "--simulate", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "final estimates" in out and "alpha" in out
    # not a terminal: a line per stage and per stop as they happen, and no cell cut off with "…"
    assert "flying" in out.splitlines() and "alpha/er1 (sysid 2): stop 1/" in out
    assert "…" not in out and "vehicles landed, disarmed, mission complete" in out
    no_emitter = tmp_path / "x.toml"
    no_emitter.write_text(scenario.read_text().split("[simulation]")[0])
    assert main(["run", str(no_emitter), "--simulate", "--out", str(tmp_path / "p")]) == 2
    assert "--simulate needs [simulation].emitter" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "nothing.db")]) == 2
    assert "no such store" in capsys.readouterr().err


@pytest.mark.slow
def test_a_second_run_starts_a_new_store(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Pulses of an earlier flight never mix with a new one: the old store is kept aside."""
    scenario = with_free_ports("single-trf", tmp_path)
    out = tmp_path / "o"
    counts = []
    for _ in range(2):
        assert main(["run", str(scenario), "--simulate", "--json", "--out", str(out)]) == 0
        counts.append(json.loads(capsys.readouterr().out)["reports"])
    # the second run has its own reports only: none resumed, and not the first run's on top of its own
    # (how many a run gets varies with the load: issue 11's reproducibility is not there yet)
    assert counts[1].get("resumed", 0) == 0 and counts[1]["accepted"] < 1.5 * counts[0]["accepted"]
    assert len(list(out.glob("operation-*.db"))) == 1


@pytest.mark.slow
def test_run_signs_its_mavlink_links(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`run --signing-key`: every link signed, and the fake vehicles (which then ignore unsigned commands)
    get the same key; the operation completes. Without the key on our side the same vehicles would not
    answer, which `tests/test_link.py` shows for the uploader."""
    scenario = with_free_ports("single-trf", tmp_path)
    key = tmp_path / "mav.key"
    key.write_text("7e" * 32)
    assert (
        main(
            [
                "run",
                str(scenario),
                "--simulate",
                "--json",
                "--signing-key",
                str(key),
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    assert doc["complete"] and doc["teams"][0]["stops_used"] == 3 and doc["operation"]


@pytest.mark.slow
def test_a_team_stops_measuring_once_its_target_is_met(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``stop_at_std_deg``: after each stop the ground applies the termination rule (the noise from the
    pulses' scatter, the t interval); once it is met the explorers are sent to their RTL item, the CR with
    them, and the estimate rests on the stops flown, with no "missing stop" warning."""
    scenario = with_free_ports("single-trf", tmp_path)
    text = scenario.read_text().replace("target_std_deg = 0.4", "stops = 5\nstop_at_std_deg = 0.5")
    scenario.write_text(text)
    assert main(["run", str(scenario), "--simulate", "--json", "--out", str(tmp_path / "o")]) == 0
    doc = json.loads(capsys.readouterr().out)
    (team,) = doc["teams"]
    # ν ≥ 12 and σ ≤ 0.5° need 2 stops of the opposed design; the estimate may also hold what an
    # explorer had begun of the next stop when the command to return reached it (a loaded machine)
    (ended,) = [
        int(m[1]) for d in doc["decisions"] if (m := re.search(r"measuring ended after stop (\d+) of 5", d))
    ]
    assert 2 <= ended < 5 and ended <= team["stops_used"] <= ended + 1, (team, doc["decisions"])
    assert not any("no data yet" in w for w in team["warnings"]), team["warnings"]
    assert doc["complete"] is True and all(v["landed"] for v in doc["landed"].values())
    assert main(["replay", str(tmp_path / "o")]) == 0  # the verdicts recomputed from the store
    assert "replay matches the recorded estimates and decisions" in capsys.readouterr().out


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_a_team_re_plans_its_stops_in_flight(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], autopilot: str
) -> None:
    """``replan_after_stops``: after each stop the remaining stops are designed toward the estimate,
    safety-checked, and the explorers' missions replaced in flight (each dialect as it does it); the
    onboard agents notice the moved stops and measure there; the missions flown are kept."""
    scenario = with_free_ports("single-trf", tmp_path)
    text = scenario.read_text().replace(
        "target_std_deg = 0.4", f'stops = 5\nreplan_after_stops = 2\nautopilot = "{autopilot}"'
    )  # one opposed stop is one line (a mirror): re-plans begin once two are in
    # at 10× a leg and a hover (12.5 s simulated) outlast an upload on a loaded machine; at 50× re-plans
    # were dropped, and the static geometry's plane-wave bias (one team, no fix, no range) showed
    scenario.write_text(text.replace("speedup = 50", "speedup = 10"))
    out = tmp_path / "o"
    assert main(["run", str(scenario), "--simulate", "--json", "--out", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    (team,) = doc["teams"]
    assert team["stops_used"] == 5 and abs(team["error_sigma"]) < 4.0, team
    assert doc["complete"] is True and all(v["landed"] for v in doc["landed"].values())
    from aoa_rescue.store import Store

    with Store(out / "operation.db") as st:
        flown = {k: json.loads(st.meta(f"replan/alpha/{k}") or "null") for k in (1, 2, 3, 4)}
    assert flown[1] is None and flown[4] is None  # from stop 2 on; never the last stop alone
    done = [k for k, v in flown.items() if v is not None]
    # at 50× on a loaded machine an upload may come too late for the next stop (then it is dropped, and
    # said): at least one of the two lands
    assert done, (flown, doc["decisions"])
    assert sorted(p.name for p in out.glob("alpha-er*-replan-*.plan")) == sorted(
        f"alpha-{v}-replan-{k}.plan" for v in ("er1", "er2") for k in done
    )
    # the stop being flown stays as planned (an upload never moves it): stops from k + 2 on are designed
    want = "stops 4–5" if done[0] == 2 else "stop 5"
    assert any(d.startswith(f"alpha: re-planned {want} toward ") for d in doc["decisions"]), doc["decisions"]
    planned = json.loads((out / "alpha-er1.plan").read_text())["mission"]["items"]
    moved = json.loads((out / f"alpha-er1-replan-{done[0]}.plan").read_text())["mission"]["items"]
    keep = 2 + done[0] + 1  # take-off, speed, the stops flown and the one being flown
    assert planned[:keep] == moved[:keep] and planned != moved
    assert main(["replay", str(out)]) == 0  # every design recomputed from the reports it rested on
    assert "in-flight decisions" in capsys.readouterr().out


@pytest.mark.slow
def test_a_noise_larger_than_planned_extends_the_stops_and_replays(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The simulated receivers at twice the planned noise, 3 stops planned, target 0.25°: a re-plan sees
    the noise in the pulses' scatter and adds stops (the CR's hold first), the collector accepts their
    reports, the fusion's σ uses the measured noise and says so, and ``replay`` recomputes every decision;
    a record altered in the store is found out."""
    scenario = with_free_ports("single-trf", tmp_path)
    text = scenario.read_text().replace(
        "target_std_deg = 0.4", "stops = 3\nreplan_after_stops = 1\nstop_at_std_deg = 0.25"
    )
    scenario.write_text(text.replace("speedup = 50", "speedup = 10\nnoise_factor = 2"))
    out = tmp_path / "o"
    assert main(["run", str(scenario), "--simulate", "--json", "--out", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    (team,) = doc["teams"]
    assert team["stops_used"] > 3, doc["decisions"]
    assert any(re.search(r"stops? added \(\d+ → \d+\)", d) for d in doc["decisions"]), doc["decisions"]
    assert any("pulses scatter" in w for w in team["warnings"]), team["warnings"]
    assert abs(team["error_sigma"]) < 4.0 and doc["complete"] is True, team
    assert main(["replay", str(out)]) == 0
    assert "replay matches the recorded estimates and decisions" in capsys.readouterr().out
    from aoa_rescue.store import Store

    with Store(out / "operation.db") as st:
        key, value = next((k, v) for k, v in st.meta_items("decision/") if k.endswith("/termination"))
        body = json.loads(value)
        body["outcome"]["met"] = not body["outcome"]["met"]
        st.set_meta(key, json.dumps(body))
    assert main(["replay", str(out)]) == 1
    assert "replay DIFFERS" in capsys.readouterr().out


def _measured(out: Path) -> tuple[set[tuple[object, ...]], set[tuple[object, ...]]]:
    """The explorers' reports, and the CR's of the pulses they heard, without their wall-clock stamps."""
    import sqlite3

    with sqlite3.connect(out / "operation.db") as db:
        rows = db.execute(
            "SELECT vehicle, stop, pulse, toa_ps, lat_deg, lon_deg, alt_m FROM reports"
        ).fetchall()
    ers = {tuple(r) for r in rows if r[0] != "cr"}
    heard = {r[2] for r in ers}
    return ers, {tuple(r) for r in rows if r[0] == "cr" and r[2] in heard}


@pytest.mark.slow
def test_a_simulation_repeats_exactly_at_any_speed_up(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The same seed at 5× and at 60×: the explorers measure the same pulses at the same positions with
    the same times of arrival, the CR the same pulses with them, and the bearing is the same to the last
    digit (the clock waits for every vehicle's start; positions go out on one grid of simulated time)."""
    docs, measured = [], []
    for speedup in (5, 60):
        scenario = with_free_ports("single-trf", tmp_path)
        scenario.write_text(scenario.read_text().replace("speedup = 50", f"speedup = {speedup}"))
        out = tmp_path / f"x{speedup}"
        assert main(["run", str(scenario), "--simulate", "--json", "--out", str(out)]) == 0
        docs.append(json.loads(capsys.readouterr().out))
        measured.append(_measured(out))
    (ers5, cr5), (ers60, cr60) = measured
    assert ers5 == ers60, len(ers5 ^ ers60)
    # the CR: the same pulses at the same positions; a ToA may differ by a few ps (seen: 4 ps, 1.2 mm, at
    # the hover's last pulse) where its position sample falls on the other side of a grid step
    cr_a, cr_b = ({r[2]: r for r in c} for c in (cr5, cr60))
    assert cr_a.keys() == cr_b.keys()
    assert all(abs(int(cr_a[p][3]) - int(cr_b[p][3])) <= 10 for p in cr_a), cr5 ^ cr60
    assert len(ers5) >= 2 * 3 * 4 and {r[1] for r in ers5} == {0, 1, 2}  # ≥ 4 of 5 pulses per hover
    a, b = (d["teams"][0] for d in docs)
    assert (a["bearing_deg"], a["std_deg"]) == (b["bearing_deg"], b["std_deg"])


@pytest.mark.slow
def test_an_expired_flight_bound_still_gives_the_estimate_marked_incomplete(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 21 §4: when the flight bound expired, ``run`` exited 2 and printed no estimate though the
    store held every stop flown. The bound here is a third of the simulated flight (in simulated seconds,
    as every simulated flight's bound now is: a wall-clock one expired on a loaded machine): the estimate of the
    stops flown by then is printed and written, marked INCOMPLETE with the reason, and the exit is 1."""
    from aoa_rescue.simulation.fleet import SimulatedFleet

    monkeypatch.setattr(SimulatedFleet, "flight_bound_s", lambda _self, planned_s: planned_s / 3)
    scenario = with_free_ports("single-trf", tmp_path)
    assert main(["run", str(scenario), "--simulate", "--json", "--out", str(tmp_path / "out")]) == 1
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert doc["complete"] is False and "missions not complete after" in doc["ended_early"]
    assert doc["teams"][0]["bearing_deg"] is not None and doc["teams"][0]["stops_used"] >= 1
    assert "INCOMPLETE: the flight was not followed to its end" in out.err


async def test_a_simulated_flight_bound_runs_on_the_simulated_clock() -> None:
    """Issue 21 §4: the flight bound was wall time while the simulated clock slows down under load, so a
    starved machine ended flights that were fine. Measured on the fleet's clock, a bound long passed on
    the wall has not expired while that clock stands still; the wall bound still ends a stuck one."""
    from types import SimpleNamespace

    from aoa_rescue.ground.ending import wait_landed
    from aoa_rescue.link.errors import LinkError

    loop = asyncio.get_running_loop()
    landed_at = loop.time() + 0.5
    v: Any = SimpleNamespace(landed=lambda: loop.time() > landed_at, label="alpha/er1")
    sim_s = 0.0  # the simulation starved: its clock does not move
    await wait_landed({"er1": v}, lambda: None, 0.1, lambda: sim_s, wall_bound_s=5.0)  # no error
    stuck: Any = SimpleNamespace(landed=lambda: False, label="alpha/er2")
    t0 = loop.time()
    with pytest.raises(LinkError, match="missions not complete after 0 s of the fleet's clock: alpha/er2"):
        await wait_landed({"er2": stuck}, lambda: None, 0.1, lambda: sim_s, wall_bound_s=0.3)
    assert 0.25 < loop.time() - t0 < 3.0


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGINT", "SIGTERM"])
def test_an_interrupted_run_still_prints_and_writes_the_estimate(tmp_path: Path, how: str) -> None:
    """Issue 21 §4: Ctrl-C (or systemd's SIGTERM) while the vehicles fly ended ``run`` with nothing
    printed. Now the first one ends the wait for the landings: the estimate of what is stored is printed
    and written, marked INCOMPLETE with the reason, and the exit is 1."""
    import signal
    import sqlite3
    import subprocess
    import sys
    import time

    scenario = with_free_ports("single-drf", tmp_path)
    out = tmp_path / "out"
    p = subprocess.Popen(
        [sys.executable, "-m", "aoa_rescue.cli", "run", str(scenario), "--simulate", "--json", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while True:  # until reports of two stops are stored
        assert time.monotonic() < deadline and p.poll() is None
        try:
            with sqlite3.connect(out / "operation.db") as db:
                if db.execute("SELECT COUNT(DISTINCT stop) FROM reports").fetchone()[0] >= 2:
                    break
        except sqlite3.OperationalError:
            pass
        time.sleep(0.2)
    p.send_signal(getattr(signal, how))
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 1, stderr[-2000:]
    doc = json.loads(stdout)
    assert doc["complete"] is False and "interrupted (Ctrl-C or SIGTERM)" in doc["ended_early"]
    assert doc["teams"][0]["bearing_deg"] is not None
    assert "INCOMPLETE" in stderr


@pytest.mark.slow
def test_a_ground_that_fails_in_flight_still_gives_the_estimate_of_what_it_stored(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue 21 §4: a background part of the ground that failed while the vehicles flew ended ``run`` with
    the error alone. Its reports are still an estimate: printed and written, INCOMPLETE with the reason,
    exit 1 (the store stays unfinished, for ``collect`` or a console to resume)."""
    from aoa_rescue.ground.vehicles import Telemetry

    real = Telemetry.check

    def failing(self: Telemetry) -> None:
        if any(v.stop() >= 2 for v in self.vehicles.values()):  # an explorer has flown two stops
            raise RuntimeError("a bug in the link watch")
        real(self)

    monkeypatch.setattr(Telemetry, "check", failing)
    scenario = with_free_ports("single-trf", tmp_path)
    assert main(["run", str(scenario), "--simulate", "--json", "--out", str(tmp_path / "out")]) == 1
    out = capsys.readouterr()
    doc = json.loads(out.out)
    assert doc["complete"] is False
    assert (
        "the ground station failed" in doc["ended_early"] and "a bug in the link watch" in doc["ended_early"]
    )
    assert doc["teams"][0]["bearing_deg"] is not None and doc["teams"][0]["stops_used"] >= 1


def test_the_pacer_slows_a_simulation_the_machine_cannot_keep_up_with_and_speeds_it_up_again() -> None:
    from aoa_rescue.simulation.pace import DOWN, LATE_HIGH_S, LATE_LOW_S, MIN_RATE, Pacer

    p = Pacer(10.0)
    t, tick_s = 0.0, 0.02

    def run(seconds: float, late_s: float) -> None:
        nonlocal t
        for _ in range(round(seconds / tick_s)):
            t += tick_s + late_s
            p.tick(t, late_s, p.rate * (tick_s + late_s), tick_s + late_s)

    run(5.0, LATE_LOW_S / 2)  # keeping up: the speed-up asked for, and nothing to say
    assert p.rate == 10.0 and p.summary() is None
    run(1.1, LATE_HIGH_S * 2)  # a second behind: a step down (two, if a window began before it)
    assert 10.0 * DOWN**2 <= p.rate < 10.0
    run(30.0, LATE_HIGH_S * 2)  # behind for long: down to real time, never below
    assert p.rate == MIN_RATE and p.lowest == MIN_RATE
    run(5.0, (LATE_LOW_S + LATE_HIGH_S) / 2)  # between the thresholds: it holds
    assert p.rate == MIN_RATE
    run(60.0, 0.0)  # room again: back to the speed-up asked for, not beyond
    assert p.rate == 10.0
    said = p.summary()
    assert (
        said is not None and "could not keep the simulation at 10×" in said and "1.0× at the slowest" in said
    )
    assert 1.0 < p.mean_rate < 10.0
    assert Pacer(0.5).rate == 0.5 and Pacer(0.5).min_rate == 0.5  # asked for slower than real time: as asked


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_the_demo_on_a_starved_machine_prints_no_false_alarm(tmp_path: Path) -> None:
    """Issue 21 §5: two CPU hogs and the run share one core, the run at nice 3 (about a fifth of a core,
    the load at which the demo printed red in every good rehearsal). The simulation slows itself down
    (a note says so: the positive event that proves the machine was starved) and the run prints no error
    and no warning, lands every vehicle and fixes the position."""
    import os
    import subprocess
    import sys

    core = max(os.sched_getaffinity(0))
    scenario = with_free_ports("demo", tmp_path)

    def pinned() -> None:
        os.sched_setaffinity(0, {core})

    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=pinned) for _ in range(2)]
    try:
        done = subprocess.run(
            [
                "nice",
                "-n",
                "3",
                sys.executable,
                "-m",
                "aoa_rescue.cli",
                "run",
                str(scenario),
                "--simulate",
                "--out",
                str(tmp_path / "out"),
            ],
            preexec_fn=pinned,
            capture_output=True,
            text=True,
            timeout=800,
        )
    finally:
        for h in hogs:
            h.kill()
            h.wait(10)
    out = done.stdout + done.stderr
    alarms = [line for line in out.splitlines() if line.startswith(("error", "warning"))]
    assert done.returncode == 0 and not alarms, out[-3000:]
    assert "this machine could not keep the simulation at 10×" in out, out[-3000:]
    assert "9 of 9 vehicles landed, disarmed, mission complete" in out
    fix = re.search(r"(\d+\.\d) m from the true position", out)
    assert fix is not None and float(fix.group(1)) < 10.0, out[-3000:]


@pytest.mark.slow
def test_an_explorer_whose_agent_is_down_is_refused_then_flown_without_and_said(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Issue 20 §2 and 21 §1 end to end: ``single-trf`` with er1's agent never started
    (``[simulation].agents_down``). The start is refused naming er1 (exit 2); with ``--fly-without
    alpha/er1`` the team flies, er2 alone measures, and the estimate (the opposed design: er2's stops
    alternate between two lines, so no mirror) covers the truth, is not ambiguous, and ends INCOMPLETE
    naming er1; no error says er1's stops lack reports (the operator chose that, and was told)."""
    scenario = with_free_ports("single-trf", tmp_path)
    text = scenario.read_text().replace("[simulation]\n", '[simulation]\nagents_down = ["alpha/er1"]\n')
    scenario.write_text(text)
    assert main(["run", str(scenario), "--simulate", "--out", str(tmp_path / "a")]) == 2
    out = capsys.readouterr()
    assert "alpha/er1 (sysid 2): start refused: its agent cannot measure (no agent" in out.out + out.err
    args = [
        "run",
        str(scenario),
        "--simulate",
        "--json",
        "--fly-without",
        "alpha/er1",
        "--out",
        str(tmp_path / "b"),
    ]
    assert main(args) == 1
    doc = json.loads(capsys.readouterr().out)
    (team,) = doc["teams"]
    assert doc["unmeasured"] == ["alpha/er1"] and doc["complete"] is False and doc["silent"] == []
    assert not team["ambiguous"] and abs(team["error_sigma"]) < 3.0
    lo, hi = team["ci95_deg"]
    assert lo <= team["true_bearing_deg"] <= hi
    texts = [e["text"] for e in doc["events"]]
    assert any("alpha/er1 (sysid 2): flies without measuring" in t for t in texts)
    assert not any("no reports for stop" in t for t in texts), texts
