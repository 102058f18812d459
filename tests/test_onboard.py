"""The field's processes, on loopback: a fake-vehicle process per drone, an onboard-agent process per drone
(simulated receiver fed by the position the autopilot reports over MAVLink), mosquitto, and `aoa-rescue
run` without --simulate. Then the faults: an agent SIGKILLed mid-stop and restarted, and the broker gone
for a whole stop and back without its store."""

from __future__ import annotations

import json
import math
import os
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from aoa_rescue.plan.missions.output import prepare
from aoa_rescue.plan.planning import plan_scenario
from aoa_rescue.plan.scenario import load_scenario
from aoa_rescue.store import Store

from .brokers import MOSQUITTO, Mosquitto
from .linkutil import free_udp_port

pytestmark = pytest.mark.skipif(MOSQUITTO is None, reason="mosquitto is not installed")

KEY = "5a" * 32
SPEEDUP = 2.0  # the fake vehicles fly twice as fast as the wall clock (GNSS time runs with them)


def scenario_text(broker_port: int, ports: list[int]) -> str:
    return f"""
[[team]]
name = "alpha"
formation = "drf"
stops = 3
radius_m = 8.0
step_m = 8.0
dtoa_sigma_m = 0.538
altitude_m = 10
hover_s = 3
center = {{ lat_deg = 46.5190, lon_deg = 6.5668 }}
vehicles = [
  {{ role = "center",   sysid = 1, link = "udpout:127.0.0.1:{ports[0]}" }},
  {{ role = "explorer", sysid = 2, link = "udpout:127.0.0.1:{ports[1]}" }},
]

[bus]
broker = "mqtt://127.0.0.1:{broker_port}"

[simulation]
pulse_period_s = 0.5
emitter = {{ lat_deg = 46.5210, lon_deg = 6.5700 }}
"""


@dataclass
class Field:
    scenario: Path
    broker: Mosquitto
    ports: list[int]
    env: dict[str, str]
    data: Path
    vehicles: list[subprocess.Popen[bytes]] = field(default_factory=list)
    agents: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def agent(self, name: str, port: int, receiver: str = "simulated") -> None:
        self.agents[name] = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "aoa_rescue.cli",
                "onboard",
                str(self.scenario),
                "--team",
                "alpha",
                "--vehicle",
                name,
                "--link",
                f"udpout:127.0.0.1:{port}",
                "--data-dir",
                str(self.data / name),
                "--seed",
                "3",
                "--receiver",
                receiver,
            ],
            env=self.env,
            stdout=subprocess.DEVNULL,
            stderr=self.log(name).open("ab"),  # what the agent says, as the journal would keep it
        )

    def log(self, name: str) -> Path:
        """The agent's log (its stderr)."""
        self.data.mkdir(parents=True, exist_ok=True)
        return self.data / f"{name}.log"

    def outbox_count(self, name: str) -> int:
        files = list((self.data / name).glob("outbox-*.db"))
        if not files:
            return 0
        try:
            with sqlite3.connect(files[0]) as db:
                return int(db.execute("SELECT COUNT(*) FROM reports").fetchone()[0])
        except sqlite3.OperationalError:  # the agent has created the file, not yet its table
            return 0

    def run(self, out: Path, *extra: str) -> subprocess.Popen[str]:
        return subprocess.Popen(
            [
                sys.executable,
                "-m",
                "aoa_rescue.cli",
                "run",
                str(self.scenario),
                "--json",
                "--out",
                str(out),
                *extra,
            ],
            env=self.env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )


@contextmanager
def field_of(tmp_path: Path) -> Iterator[Field]:
    """mosquitto, two fake-vehicle processes where their missions take off, two agents."""
    broker = Mosquitto(tmp_path)
    broker.start()
    ports = [free_udp_port(), free_udp_port()]
    path = tmp_path / "field.toml"
    path.write_text(scenario_text(broker.port, ports))
    env = os.environ | {
        "AOA_REPORT_KEY_ALPHA": KEY,
        "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src"),
    }
    f = Field(path, broker, ports, env, tmp_path / "onboard")
    missions = {m.vehicle: m for _, m in prepare(load_scenario(path)).missions()}
    try:
        for name, port in zip(("cr", "er1"), ports, strict=True):
            m = missions[name]
            f.vehicles.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "aoa_rescue.cli",
                        "fake-vehicle",
                        "--sysid",
                        str(m.sysid),
                        "--listen",
                        f"udpin:127.0.0.1:{port}",
                        "--home",
                        f"{m.home_lat_e7 / 1e7},{m.home_lon_e7 / 1e7}",
                        "--speedup",
                        str(SPEEDUP),
                    ],
                    env=env,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
            f.agent(name, port)
        yield f
    finally:
        for p in [*f.vehicles, *f.agents.values()]:
            if p.poll() is None:
                p.kill()
                p.wait(10)
        broker.stop()


def _truth_bearing(path: Path) -> float:
    from aoa_rescue.geodesy import geodetic_to_enu

    s = load_scenario(path)
    em, c = s.simulation.emitter, s.teams[0].center
    assert em is not None
    e, n, _ = geodetic_to_enu(em.lat_deg, em.lon_deg, 0.0, c.lat_deg, c.lon_deg)
    return math.degrees(math.atan2(float(e), float(n))) % 360.0


def _finish(f: Field, run: subprocess.Popen[str], timeout_s: float = 150.0) -> dict[str, object]:
    out, err = run.communicate(timeout=timeout_s)
    assert run.returncode == 0, err[-3000:]
    doc: dict[str, object] = json.loads(out)
    (team,) = doc["teams"]  # type: ignore[misc]
    truth = _truth_bearing(f.scenario)
    err_sigma = math.remainder(team["bearing_deg"] - truth, 360.0) / team["std_deg"]
    assert abs(err_sigma) < 4.0, (team, truth)
    assert team["stops_used"] == plan_scenario(load_scenario(f.scenario)).teams[0].stops
    assert doc["complete"] is True and doc["silent"] == []
    return doc


def _stored(out: Path, vehicle: str) -> list[int]:
    with Store(out / "operation.db") as s:
        return sorted(r.seq for r in s.reports() if r.vehicle == vehicle)


@pytest.mark.slow  # 50 s since the flight lands as ArduCopter does (RTL loiter, slow final descent)
def test_field_processes_end_to_end(tmp_path: Path) -> None:
    """Agents + fake vehicles + mosquitto + run (not --simulate): the bearing within 4 σ of the truth, every
    report the agents committed is in the ground's store exactly once."""
    with field_of(tmp_path) as f:
        run = f.run(tmp_path / "out")
        _finish(f, run)
        for name in ("cr", "er1"):
            seqs = _stored(tmp_path / "out", name)
            assert seqs == list(range(1, f.outbox_count(name) + 1)) and seqs, name
        # the agent says what it does (issue 21 §3): the operation it joined, its mission, each stop
        said = f.log("er1").read_text()
        assert "joined operation" in said and "mission of" in said and "measuring stop 1 " in said, said


@pytest.mark.slow
def test_two_sorties_in_a_row_with_the_same_agents(tmp_path: Path) -> None:
    """Issue 21 §2: the agents (no ``--op``) stayed on the first operation when it ended, and a second
    sortie flew its whole mission for 0 reports (now its start would be refused: "no agent in this
    operation"). An agent follows operations: when the ground says its operation has finished, it
    delivers what is left and joins the next genuine claim. Two runs in a row, the same agent and vehicle
    processes: both complete, each store holds its own operation's reports."""
    with field_of(tmp_path) as f:
        ops = []
        for k in (1, 2):
            run = f.run(tmp_path / f"out{k}")
            doc = _finish(f, run)
            ops.append(doc["operation"])
            assert _stored(tmp_path / f"out{k}", "er1"), k
        assert ops[0] != ops[1]
        assert all(p.poll() is None for p in f.agents.values())  # the same processes served both
        said = f.log("er1").read_text()
        assert said.count("joined operation") == 2, said
        assert f"operation {ops[0]} finished by its ground station; everything delivered" in said, said
        for k, op in zip((1, 2), ops, strict=True):
            with Store(tmp_path / f"out{k}" / "operation.db") as st:
                assert {r.op for r in st.reports()} == {op}


@pytest.mark.slow
def test_no_drone_arms_while_an_agent_is_missing_or_on_another_key(tmp_path: Path) -> None:
    """Issue 21 §1 with the field processes: er1's agent runs on another team key (two laptops each made
    one), the CR's is not started. ``run`` uploads, waits its 30 s for the agents, then refuses the start
    naming both vehicles with the reason and the way out; no vehicle arms (exit 2)."""
    with field_of(tmp_path) as f:
        for name in ("cr", "er1"):
            f.agents[name].kill()
            f.agents[name].wait(10)
        f.env = f.env | {"AOA_REPORT_KEY_ALPHA": "ab" * 32}  # the other laptop's key
        f.agent("er1", f.ports[1])
        f.env = f.env | {"AOA_REPORT_KEY_ALPHA": KEY}
        run = f.run(tmp_path / "out")
        _out, err = run.communicate(timeout=150)
        assert run.returncode == 2, err[-3000:]
        refused = [line for line in err.splitlines() if "start refused" in line]
        assert any(line.startswith("error: alpha/cr (sysid 1): start refused") for line in refused), err
        assert any("alpha/er1 (sysid 2): start refused" in line for line in refused), err
        assert "no agent in this operation (not running, or on another team key?)" in err
        assert "--fly-without alpha/er1" in err
        said = f.log("er1").read_text()
        assert "not signed with team alpha's key" in said, said  # the agent on the drone says why too
        with Store(tmp_path / "out" / "operation.db") as st:
            assert st.count() == 0


def _until_measured(f: Field, run: subprocess.Popen[str], n: int) -> None:
    """Until er1's agent has committed ``n`` reports (bounded; the run must still be going)."""
    deadline = time.monotonic() + 120
    while f.outbox_count("er1") < n:
        assert time.monotonic() < deadline and run.poll() is None
        time.sleep(0.05)


@pytest.mark.slow
def test_agent_sigkilled_mid_stop_and_restarted_loses_nothing(tmp_path: Path) -> None:
    """SIGKILL er1's agent once it has measured a few pulses of its stops, restart it on the same outbox:
    numbering continues, what was never acknowledged is sent again, nothing is stored twice."""
    with field_of(tmp_path) as f:
        run = f.run(tmp_path / "out")
        _until_measured(f, run, 4)
        f.agents["er1"].kill()
        f.agents["er1"].wait(10)
        before = f.outbox_count("er1")
        f.agent("er1", f.ports[1])
        _finish(f, run)
        seqs = _stored(tmp_path / "out", "er1")
        assert seqs == list(range(1, f.outbox_count("er1") + 1))
        assert f.outbox_count("er1") > before  # it went on measuring after the restart


@pytest.mark.slow
def test_broker_gone_for_a_stop_and_back_without_its_store(tmp_path: Path) -> None:
    """mosquitto killed for about one hover and restarted empty (its sessions and queues gone): the agents
    buffer, publish their backlog when it returns, and whatever reached nobody (the ground was not yet
    subscribed again) is asked for again and sent from the outboxes; the result is complete."""
    with field_of(tmp_path) as f:
        run = f.run(tmp_path / "out")
        _until_measured(f, run, 3)
        f.broker.kill()
        for p in f.broker.dir.glob("mosquitto.db*"):
            p.unlink()
        time.sleep(3.0 / SPEEDUP + 0.5)  # a whole hover of the simulated flight
        f.broker.start()
        doc = _finish(f, run)
        for name in ("cr", "er1"):
            assert _stored(tmp_path / "out", name) == list(range(1, f.outbox_count(name) + 1))
        reports = doc["reports"]
        assert isinstance(reports, dict)
        assert reports.get("reconnects", 0) >= 1
        # the ground re-subscribes only after its claim check (a 1 s wait for a retained claim the empty
        # broker no longer has), the agents publish their backlog within 0.2 s: that backlog reached nobody
        assert reports.get("resend_requests", 0) >= 1


@pytest.mark.slow
def test_a_failed_receiver_is_said_through_the_autopilot_while_the_team_flies(tmp_path: Path) -> None:
    """er1's UWB receiver cannot be opened; the operator flies it anyway (``--fly-without alpha/er1``, said
    as a warning; without it the start is refused, tested in ``test_field.py``): its agent
    says so in a STATUSTEXT to its autopilot, the fake vehicle routes it to the ground station as ArduPilot
    routes between its ports, and ``run`` prints it while the team flies; er1's stops raise no
    missing-report error (the operator chose to fly it without measuring, and was told), and the result
    is incomplete, naming er1 as flown without measuring (exit 1)."""
    with field_of(tmp_path) as f:
        f.agents["er1"].kill()
        f.agents["er1"].wait(10)
        f.agent("er1", f.ports[1], receiver="serial:/dev/ttyAOA-no-such-uwb:115200")
        run = f.run(tmp_path / "out", "--fly-without", "alpha/er1")
        out, err = run.communicate(timeout=150)
        assert run.returncode == 1, err[-3000:]
        doc = json.loads(out)
        said = [e["text"] for e in doc["events"]]
        routed = [t for t in said if "AOA er1: receiver: cannot open" in t]
        assert routed and routed[0].startswith("alpha/er1 (sysid 2): "), said
        assert not any("no reports for stop" in t for t in said), said
        assert "AOA er1: receiver: cannot open" in err  # as it flew
        assert doc["complete"] is False and doc["unmeasured"] == ["alpha/er1"] and doc["silent"] == []
        assert any("alpha/er1 (sysid 2): flies without measuring (receiver" in t for t in said), said
