"""The data path as an attacker and a crash see it: every payload accepted or rejected with a reason,
operations kept apart, acknowledged means stored (collector and mosquitto SIGKILLed mid-stream)."""

from __future__ import annotations

import asyncio
import functools
import json
import os
import random
import re
import signal
import sqlite3
import subprocess
import sys
import time
import tomllib
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aoa_rescue.aio import cancel_and_wait
from aoa_rescue.bus.broker import BrokerAddress
from aoa_rescue.bus.collector import Collector, GroundConflictError, Outcome
from aoa_rescue.bus.intake import MAX_STORED_REJECTIONS
from aoa_rescue.bus.reporter import Reporter, status_payload
from aoa_rescue.fusion.operation import fuse
from aoa_rescue.plan.planning import plan_scenario
from aoa_rescue.plan.scenario import Scenario, load_scenario, parse_scenario
from aoa_rescue.report import MAX_PAYLOAD_BYTES, ToaReport, status_topic, toa_topic
from aoa_rescue.simulation.fleet import SimulatedFleet
from aoa_rescue.simulation.synthetic import EPOCH, synthetic_reports
from aoa_rescue.simulation.truth import with_truth
from aoa_rescue.store import Store

from .brokers import MOSQUITTO, Mosquitto
from .linkutil import ROOT, free_udp_port

OP = "synthetic"
T0 = EPOCH.timestamp()
KEY = bytes(range(32))


@pytest.fixture(scope="module")
def trf() -> tuple[Scenario, list[ToaReport], dict[str, int]]:
    s = load_scenario(ROOT / "missions" / "single-trf.toml")
    tp = plan_scenario(s).teams[0]
    assert s.simulation.emitter is not None
    reports = synthetic_reports(tp.team, tp, s.simulation.emitter, s.simulation, np.random.default_rng(9))
    return s, [r.signed(KEY) for r in reports], {tp.team.name: tp.stops}


def make(
    s: Scenario, store: Store, planned: dict[str, int], address: BrokerAddress | None = None
) -> Collector:
    return Collector(
        s,
        store,
        address or BrokerAddress("127.0.0.1"),
        planned,
        op=OP,
        started_s=T0,
        keys={"alpha": KEY},
        clock=lambda: T0 + 3600,
    )


def topic(r: ToaReport) -> str:
    return toa_topic(r.op, r.team, r.vehicle)


# --- one message never stops collection -------------------------------------------------------------


def test_payloads_that_crashed_the_collector_are_rejected_with_a_reason(
    trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path
) -> None:
    s, reports, planned = trf
    good = reports[0]
    huge_pulse = json.dumps(asdict(good) | {"pulse": 2**63}).encode()
    cases = {
        b"[" * 1000 + b"]" * 1000: "rejected:malformed",  # RecursionError in json
        huge_pulse: "rejected:pulse_out_of_range",  # OverflowError in the SQLite insert
        b"x" * (MAX_PAYLOAD_BYTES + 1): "rejected:too_large",
        b'{"v": 2, "pulse": ' + b"9" * 5000 + b"}": "rejected:malformed",  # beyond int_max_str_digits
        b"\xff\xfe": "rejected:malformed",
    }
    with Store(tmp_path / "s.db") as store:
        col = make(s, store, planned)
        for payload, reason in cases.items():
            with store.transaction():
                assert col.handle(topic(good), payload) is Outcome.REJECTED
            assert col.counts[reason] >= 1, reason
        assert col.handle(topic(good), good.to_json()) is Outcome.ACCEPTED


def test_a_team_that_ended_early_keeps_the_reports_of_the_stop_it_had_begun(
    trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path
) -> None:
    """Measuring ended after stop 2 of 3 (``planned`` 2) while an explorer had begun stop 3: its reports
    are real measurements and are kept (the missions' stops are the range), the estimate counts no stop
    as missing; a stop beyond every mission is still out of range."""
    s, reports, planned = trf
    K = planned["alpha"]
    with Store(tmp_path / "s.db") as store:
        ended = {"alpha": K - 1}
        col = Collector(
            s, store, BrokerAddress("127.0.0.1"), ended, op=OP, started_s=T0, keys={"alpha": KEY},
            clock=lambda: T0 + 3600, stop_range=dict(planned),
        )  # fmt: skip
        late = [r for r in reports if r.stop == K - 1 and r.role == "explorer"]
        assert late
        for r in reports:
            with store.transaction():
                assert col.handle(topic(r), r.to_json()) is Outcome.ACCEPTED, r
        beyond = replace(late[0], stop=K, pulse=late[0].pulse + 10_000, seq=10_000).signed(KEY)
        with store.transaction():
            assert col.handle(topic(beyond), beyond.to_json()) is Outcome.REJECTED
        assert col.counts["rejected:stop_out_of_range"] == 1
        (team,) = col.fuse_now().teams
        assert team.missing_stops == () and K - 1 in team.stops_used


@settings(max_examples=300, deadline=None)
@given(
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
        lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=6),
        max_leaves=30,
    ),
    st.sampled_from(["team", "pulse", "stop", "seq", "op", "time_utc", "toa_ps", "lat_deg", "sig", "v"]),
)
def test_any_field_value_is_accepted_or_rejected_never_raised(value: object, name: str) -> None:
    s, r = _one_report()
    with Store(":memory:") as store:
        col = make(s, store, {"alpha": 3})
        payload = json.dumps(asdict(r) | {name: value}).encode()
        assert col.handle(topic(r), payload) in (Outcome.ACCEPTED, Outcome.REJECTED, Outcome.DUPLICATE)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=3000), st.sampled_from([0, 1]), st.text(max_size=60))
def test_any_bytes_on_any_topic_are_rejected_never_raised(payload: bytes, qos: int, suffix: str) -> None:
    s, r = _one_report()
    with Store(":memory:") as store:
        col = make(s, store, {"alpha": 3})
        for t in (topic(r), f"aoa/v2/{OP}/{suffix}", suffix):
            assert col.handle(t, payload, qos) is Outcome.REJECTED
        assert sum(v for k, v in col.counts.items() if k.startswith("rejected:")) == 3


@functools.cache
def _one_report() -> tuple[Scenario, ToaReport]:
    s = load_scenario(ROOT / "missions" / "single-trf.toml")
    tp = plan_scenario(s).teams[0]
    assert s.simulation.emitter is not None
    return s, synthetic_reports(tp.team, tp, s.simulation.emitter, s.simulation, np.random.default_rng(1))[
        0
    ].signed(KEY)


def test_conflicts_other_operations_stale_times_and_floods_have_their_own_reasons(
    trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path
) -> None:
    s, reports, planned = trf
    good = reports[0]
    with Store(tmp_path / "c.db") as store:
        col = make(s, store, planned)
        assert col.handle(topic(good), good.to_json()) is Outcome.ACCEPTED
        assert col.handle(topic(good), good.to_json()) is Outcome.DUPLICATE
        conflict = replace(good, toa_ps=good.toa_ps + 1000).signed(KEY)
        assert col.handle(topic(good), conflict.to_json()) is Outcome.REJECTED
        same_seq = replace(good, pulse=good.pulse + 10_000).signed(KEY)
        assert col.handle(topic(good), same_seq.to_json()) is Outcome.REJECTED
        assert col.counts["rejected:conflicting_duplicate"] == 2
        old = replace(reports[1], op="20251001-000000-aaaaaa").signed(KEY)  # a replay of another operation
        assert col.handle(topic(good), old.to_json()) is Outcome.REJECTED  # on this operation's topic
        assert col.handle(topic(old), old.to_json()) is Outcome.REJECTED  # on its own
        assert col.counts["rejected:other_operation"] == 2
        stale = replace(reports[1], time_utc="2025-06-01T00:00:00Z").signed(KEY)
        future = replace(reports[1], time_utc="2027-06-01T00:00:00Z").signed(KEY)
        for r in (stale, future):
            assert col.handle(topic(r), r.to_json()) is Outcome.REJECTED
        assert col.counts["rejected:outside_operation_time"] == 2
        unsigned = replace(reports[1], sig=None)
        assert col.handle(topic(unsigned), unsigned.to_json()) is Outcome.REJECTED
        assert col.counts["rejected:unsigned"] == 1
        assert col.handle(topic(reports[1]), reports[1].to_json(), qos=0) is Outcome.REJECTED
        assert col.counts["rejected:qos0"] == 1
        # a vehicle with a valid key cannot flood one stop: pulses beyond the cap are refused
        er = next(r for r in reports if r.vehicle == "er1")
        n = 0
        for i in range(1, 400):
            r = replace(er, pulse=er.pulse + 1000 * i, seq=10_000 + i).signed(KEY)
            n += col.handle(topic(r), r.to_json()) is Outcome.ACCEPTED
        assert col.counts["rejected:too_many_pulses"] > 0 and n < 100
        assert store.count() == 1 + n


def test_rejections_are_bounded_in_rows_bytes_and_log_lines(
    trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    s, reports, planned = trf
    with Store(tmp_path / "f.db") as store:
        col = make(s, store, planned)
        junk = b"{" + b"a" * (MAX_PAYLOAD_BYTES - 10)
        with store.transaction():
            for _ in range(3000):
                col.handle(topic(reports[0]), junk)
        assert col.counts["rejected:malformed"] == 3000
        rows = store.db.execute("SELECT COUNT(*), MAX(LENGTH(payload)), MAX(LENGTH(detail)) FROM rejections")
        count, longest, detail = rows.fetchone()
        assert count == MAX_STORED_REJECTIONS and longest <= 512 and detail <= 200
    assert len([r for r in caplog.records if "rejected" in r.getMessage()]) <= 15
    assert max(len(r.getMessage()) for r in caplog.records) < 400


def test_status_of_vehicles_outside_the_scenario_is_not_kept(
    trf: tuple[Scenario, list[ToaReport], dict[str, int]],
) -> None:
    s, _, planned = trf
    with Store(":memory:") as store:
        col = make(s, store, planned)
        for i in range(2000):
            col._on_message(f"aoa/v2/{OP}/alpha/x{i}/status", b'{"state": "online"}', 1)
        topic = status_topic(OP, "alpha", "er1")
        col._on_message(topic, status_payload("online", 7, key=KEY, topic=topic), 1)
        assert list(col.vehicle_status) == [("alpha", "er1")] and col.announced_seq[("alpha", "er1")] == 7


@pytest.mark.parametrize(
    ("payload", "counted"),
    [
        (b"", "ignored:status_cleared"),  # an administrator clears the retained status (issue 19, H1)
        (b"not json", "rejected:status_malformed"),
        (b"[1, 2]", "rejected:status_malformed"),
        (b'{"state": 5}', "rejected:status_malformed"),
        (b'{"state": "online", "last_seq": 9007199254740992}', "rejected:status_unsigned"),  # M1
        (b'{"state": "online", "last_seq": 99, "sig": "00"}', "rejected:status_forged"),
    ],
)
def test_a_status_that_is_not_a_signed_status_is_counted_and_changes_nothing(
    trf: tuple[Scenario, list[ToaReport], dict[str, int]], payload: bytes, counted: str
) -> None:
    """On main (9581009) the first three raised UnboundLocalError and stopped the ground; the forged ones
    announced 2⁵³ reports (run waited, then said 9 × 10¹⁵ missing) and chose the resend ranges."""
    s, _, planned = trf
    topic = status_topic(OP, "alpha", "er1")
    with Store(":memory:") as store:
        col = make(s, store, planned)
        col._on_message(topic, status_payload("online", 3, key=KEY, topic=topic), 1)  # the genuine one
        col._on_message(topic, payload, 1)
        assert col.counts[counted] == 1
        assert col.vehicle_status == {("alpha", "er1"): "online"} and col.announced_seq[("alpha", "er1")] == 3
        # a genuine status signed for another vehicle's topic is not this vehicle's
        moved = status_payload("online", 50, key=KEY, topic=status_topic(OP, "alpha", "er2"))
        col._on_message(topic, moved, 1)
        assert col.counts["rejected:status_forged"] >= 1 and col.announced_seq[("alpha", "er1")] == 3
        # signed, but more reports than the vehicle could ever have made
        col._on_message(topic, status_payload("online", 10**9, key=KEY, topic=topic), 1)
        assert col.counts["rejected:status_seq"] == 1 and col.announced_seq[("alpha", "er1")] == 3


# --- against mosquitto, as processes ----------------------------------------------------------------

needs_mosquitto = pytest.mark.skipif(
    MOSQUITTO is None, reason="mosquitto not installed (.ci/run installs it)"
)


def _scenario_with_long_hovers(tmp_path: Path, port: int) -> Path:
    text = (ROOT / "missions" / "single-trf.toml").read_text().replace("hover_s = 5", "hover_s = 60")
    text = text.replace(
        "target_std_deg = 0.4", "stops = 3"
    )  # a stream of ~550 reports, whatever the prediction
    bus = f'[bus]\nbroker = "mqtt://127.0.0.1:{port}"\nallow_unsigned = true\n\n'
    text = text.replace("[simulation]", bus + "[simulation]")
    p = tmp_path / "long.toml"
    p.write_text(text)
    return p


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("AOA_REPORT_KEY")}
    return env | {"PYTHONPATH": f"{ROOT}:{ROOT / 'src'}"}


def _collector(scenario: Path, db: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "aoa_rescue.cli",
            "collect",
            str(scenario),
            "--db",
            str(db),
            "--op",
            OP,
            "--started-s",
            str(T0 - 60),
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def _wait_online(port: int, timeout_s: float = 60.0) -> None:
    """Until the collector has claimed the operation (it subscribes first, then says so, retained)."""
    import paho.mqtt.client as mqtt

    state: list[str] = []
    c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"probe-{os.getpid()}")
    c.on_message = lambda _c, _u, m: state.append(json.loads(m.payload).get("state"))
    c.connect("127.0.0.1", port)
    c.subscribe(f"aoa/v2/{OP}/ground/status", qos=1)
    deadline = time.monotonic() + timeout_s
    try:
        while "online" not in state:
            assert time.monotonic() < deadline, "the collector did not come up"
            c.loop(timeout=0.1)
            if state and state[-1] != "online":  # a stale claim: resubscribe to see the next retained one
                state.clear()
                c.unsubscribe(f"aoa/v2/{OP}/ground/status")
                c.subscribe(f"aoa/v2/{OP}/ground/status", qos=1)
    finally:
        c.disconnect()


def _publisher(scenario: Path, port: int, acked: Path, period_s: str) -> list[str]:
    """The command line of the vehicle fleet process (``tests/publisher.py``)."""
    return [
        sys.executable,
        "-m",
        "tests.publisher",
        str(scenario),
        str(port),
        OP,
        str(acked),
        "--period-s",
        period_s,
    ]


def _acked(path: Path) -> set[tuple[str, int]]:
    out = set()
    for line in path.read_text().splitlines():
        if line != "done":
            v, seq = line.split()
            out.add((v, int(seq)))
    return out


def _stored(db: Path) -> list[tuple[str, int]]:
    with sqlite3.connect(db) as c:
        return [(v, int(s)) for v, s in c.execute("SELECT vehicle, seq FROM reports")]


def _wait_for(cond: object, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return True
        time.sleep(0.1)
    return False


@needs_mosquitto
@pytest.mark.parametrize(
    "times", [pytest.param(2, id="2-kills"), pytest.param(20, id="20-kills", marks=pytest.mark.slow)]
)
def test_collector_sigkilled_at_random_moments_loses_nothing_acknowledged(tmp_path: Path, times: int) -> None:
    """A stream of ~550 reports; the collector is SIGKILLed ``times`` times at random moments and
    restarted; at the end every report the broker acknowledged to a vehicle is in the store exactly once."""
    broker = Mosquitto(tmp_path, durable=True)
    broker.start()
    try:
        scenario = _scenario_with_long_hovers(tmp_path, broker.port)
        env = _env()
        db, acked = tmp_path / "op.db", tmp_path / "acked.txt"
        col = _collector(scenario, db, env)
        _wait_online(broker.port)  # subscribed: the persistent session exists from here on
        pub = subprocess.Popen(
            _publisher(scenario, broker.port, acked, "0.02" if times > 2 else "0.005"),
            cwd=ROOT,
            env=env,
        )
        rng = random.Random(20)
        kills = 0
        try:
            for _ in range(times):
                time.sleep(rng.uniform(0.1, 0.6))
                col.send_signal(signal.SIGKILL)
                col.wait(10)
                kills += 1
                time.sleep(rng.uniform(0.0, 0.3))
                col = _collector(scenario, db, env)
            assert pub.wait(120) == 0
            sent = _acked(acked)
            assert len(sent) > 500
            assert _wait_for(lambda: set(_stored(db)) >= sent, 60), (
                "acknowledged reports missing from the store"
            )
        finally:
            col.terminate()
            col.wait(10)
            pub.kill()
            pub.wait(10)
        stored = _stored(db)
        assert len(stored) == len(set(stored)) == len(sent) and kills == times
    finally:
        broker.stop()


@pytest.mark.slow
@needs_mosquitto
def test_mosquitto_sigkilled_with_a_queue_for_the_collector_loses_nothing(tmp_path: Path) -> None:
    broker = Mosquitto(tmp_path, durable=True)
    broker.start()
    try:
        scenario = _scenario_with_long_hovers(tmp_path, broker.port)
        env = _env()
        db, acked = tmp_path / "op.db", tmp_path / "acked.txt"
        col = _collector(scenario, db, env)
        _wait_online(broker.port)
        col.send_signal(signal.SIGKILL)  # the collector is away: the broker queues for its session
        col.wait(10)
        pub = subprocess.run(
            _publisher(scenario, broker.port, acked, "0"),
            cwd=ROOT,
            env=env,
            timeout=120,
            check=True,
        )
        assert pub.returncode == 0
        sent = _acked(acked)
        assert len(sent) > 500 and _stored(db) == []
        broker.kill()  # SIGKILL while it holds the whole stream for the collector
        broker.start()
        col = _collector(scenario, db, env)
        try:
            got = _wait_for(lambda: set(_stored(db)) >= sent, 30)
            assert got, f"the broker's queue was lost: {len(set(_stored(db)) & sent)} of {len(sent)} arrived"
        finally:
            col.terminate()
            col.wait(10)
        stored = _stored(db)
        assert len(stored) == len(set(stored)) == len(sent)
    finally:
        broker.stop()


@needs_mosquitto
async def test_a_second_driving_ground_station_is_refused(
    trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path
) -> None:
    s, _, planned = trf
    broker = Mosquitto(tmp_path)
    broker.start()
    try:
        with Store(tmp_path / "a.db") as a, Store(tmp_path / "b.db") as b:
            first = make(s, a, planned, broker.address)
            task = asyncio.create_task(first.run())
            await asyncio.wait_for(first.connected.wait(), 10)
            second = make(s, b, planned, broker.address)
            with pytest.raises(GroundConflictError, match=re.escape(f"operation {OP} is already driven")):
                await asyncio.wait_for(second.run(), 10)
            assert not task.done()  # the first one was not disturbed
            await cancel_and_wait([task])
    finally:
        broker.stop()


@pytest.mark.slow
@needs_mosquitto
async def test_a_flood_of_50k_forged_reports_changes_nothing(tmp_path: Path) -> None:
    """While genuine signed reports stream in, another process floods the operation's topic with 50 000
    forged ones: every genuine report is stored, the estimate equals the clean one, memory stays bounded."""
    import resource

    broker = Mosquitto(tmp_path)
    broker.start()
    try:
        text = (ROOT / "missions" / "single-trf.toml").read_text().replace("hover_s = 5", "hover_s = 60")
        text = text.replace("target_std_deg = 0.4", "stops = 3")  # as many reports, whatever the prediction
        s = parse_scenario(tomllib.loads(text))
        tp = plan_scenario(s).teams[0]
        assert s.simulation.emitter is not None
        made = synthetic_reports(tp.team, tp, s.simulation.emitter, s.simulation, np.random.default_rng(5))
        genuine = [r.signed(KEY) for r in made]
        planned = {"alpha": tp.stops}
        clean = fuse(s, genuine, planned).teams[0]
        with Store(tmp_path / "flood.db") as store:
            col = make(s, store, planned, broker.address)
            task = asyncio.create_task(col.run())
            await asyncio.wait_for(col.connected.wait(), 10)
            rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            flood = await asyncio.create_subprocess_exec(
                sys.executable,
                "-m",
                "tests.flooder",
                str(broker.port),
                OP,
                genuine[0].to_json().decode(),
                "50000",
                cwd=ROOT,
                env=_env(),
                stdout=asyncio.subprocess.PIPE,
            )
            reps = {v.name: Reporter(broker.address, OP, "alpha", v.name, key=KEY) for v in tp.team.vehicles}
            tasks = [asyncio.create_task(r.run()) for r in reps.values()]
            try:
                for r in genuine:
                    reps[r.vehicle].resend(r)
                    await asyncio.sleep(0.005)
                out, _ = await asyncio.wait_for(flood.communicate(), 150)
                sent = int(out.decode().strip())
                deadline = time.monotonic() + 90
                while col.counts["accepted"] < len(genuine) or _rejected(col) < sent:
                    assert time.monotonic() < deadline, dict(col.counts)
                    await asyncio.sleep(0.1)
            finally:
                await cancel_and_wait([*tasks, task])
            grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
            rejected = {k: v for k, v in col.counts.items() if k.startswith("rejected:")}
            print(
                f"flood: {sent} sent, {sum(rejected.values())} rejected {rejected}; peak RSS +{grown_mb:.0f} MB"
            )
            assert sent == 50_000 and col.counts["accepted"] == len(genuine) and _rejected(col) == sent
            assert {r.key for r in store.reports()} == {r.key for r in genuine}
            est = col.fuse_now().teams[0]
            assert est.bearing_deg == pytest.approx(clean.bearing_deg, abs=1e-9)
            assert est.std_deg == pytest.approx(clean.std_deg, abs=1e-12)
            assert (
                store.db.execute("SELECT COUNT(*) FROM rejections").fetchone()[0] <= 8 * MAX_STORED_REJECTIONS
            )
            assert grown_mb < 200
    finally:
        broker.stop()


def _rejected(col: Collector) -> int:
    return sum(v for k, v in col.counts.items() if k.startswith("rejected:"))


# --- whole operations ---------------------------------------------------------------------------------


def _operation_scenario(port: int | None, speedup: int = 50) -> Scenario:
    text = (ROOT / "missions" / "single-trf.toml").read_text().replace("speedup = 50", f"speedup = {speedup}")
    text = re.sub(r"udpout:127\.0\.0\.1:\d+", lambda _m: f"udpout:127.0.0.1:{free_udp_port()}", text)
    if port is not None:
        text = text.replace("[simulation]", f'[bus]\nbroker = "mqtt://127.0.0.1:{port}"\n\n[simulation]')
    return parse_scenario(tomllib.loads(text), name="op")


@pytest.mark.slow
@needs_mosquitto
async def test_reports_of_an_earlier_operation_cannot_enter_the_next(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The same team keys in two operations. Between them an attacker holds operation 1's reports; once
    operation 2 starts (its id is on the bus) it replays them on operation 2's topics, as they are and with
    the operation id rewritten. Operation 2 rejects every one and its fix is right."""
    from aoa_rescue.ground.run import run_operation

    monkeypatch.setenv("AOA_REPORT_KEY_ALPHA", "5a" * 32)
    broker = Mosquitto(tmp_path)
    broker.start()
    try:
        s = _operation_scenario(broker.port)
        first = await run_operation(s, tmp_path / "one", fleet=SimulatedFleet(s))
        with Store(first.db_path) as old:
            held = [(r, r.to_json()) for r in old.reports()]
        assert first.complete and len(held) > 40

        async def attacker() -> int:
            sent = 0
            async with broker.address.client("attacker", clean_session=True) as c:
                await c.subscribe("aoa/v2/+/ground/status", qos=1)
                async with asyncio.timeout(60):
                    async for m in c.messages:
                        op = str(m.topic).split("/")[2]
                        if op != first.op and b'"online"' in bytes(m.payload):  # type: ignore[arg-type]
                            break
                for r, payload in held:
                    rewritten = json.dumps(json.loads(payload) | {"op": op}).encode()
                    for p in (payload, rewritten):
                        await c.publish(toa_topic(op, r.team, r.vehicle), p, qos=1)
                        sent += 1
                    await c.publish(toa_topic(first.op, r.team, r.vehicle), payload, qos=1)  # nobody listens
            return sent

        s2 = _operation_scenario(broker.port)
        second, sent = await asyncio.gather(
            run_operation(s2, tmp_path / "two", fleet=SimulatedFleet(s2)), attacker()
        )
        assert sent == 2 * len(held)
        assert second.counts["rejected:other_operation"] == len(held)
        assert second.counts["rejected:bad_signature"] == len(held)
        second = with_truth(second, s2)  # what the simulation knows, as `run --simulate` adds it
        assert second.complete and second.fix_error_m is None  # one team: a bearing, no fix
        (team,) = second.to_json()["teams"]  # type: ignore[misc]
        assert abs(team["error_sigma"]) < 4.5 and team["stops_used"] == second.missions.plan.teams[0].stops
        with Store(second.db_path) as new:
            assert {r.op for r in new.reports()} == {second.op} != {first.op}
        # the first operation's broker session was ended: nothing was queued for it meanwhile
        async with broker.address.client(f"aoa-ground-{first.op}", clean_session=False) as c:
            await c.subscribe(f"aoa/v2/{first.op}/+/+/toa", qos=1)
            with pytest.raises(TimeoutError):
                async with asyncio.timeout(1.0):
                    await anext(aiter(c.messages))
    finally:
        broker.stop()


@pytest.mark.slow
@needs_mosquitto
async def test_a_broker_outage_longer_than_the_flight_is_an_incomplete_result(tmp_path: Path) -> None:
    from aoa_rescue.cli.run import _say_incomplete
    from aoa_rescue.ground.run import Progress, run_operation

    broker = Mosquitto(tmp_path)
    broker.start()
    s = _operation_scenario(broker.port, speedup=10)

    def on_progress(p: Progress) -> None:
        if p.stage == "flying" and broker.proc is not None and p.reports > 0:
            broker.kill()

    result = await run_operation(s, tmp_path / "o", fleet=SimulatedFleet(s), on_progress=on_progress)
    assert broker.proc is None, "the broker was never stopped"
    doc = result.to_json()
    # the vehicles' counts live on the bus: with the broker still gone nothing can vouch for the result
    assert not result.complete and doc["complete"] is False and doc["bus_down_at_end"] is True
    from rich.console import Console

    console = Console(record=True, width=200)
    assert _say_incomplete(result, console) is False
    text = console.export_text()
    assert "INCOMPLETE" in text and "broker was unreachable when the flight ended" in text


@pytest.mark.slow
async def test_a_collector_that_cannot_store_ends_the_operation_loudly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from aoa_rescue.ground.run import run_operation

    real = Store.add_report
    calls = {"n": 0}

    def failing(self: Store, *args: object, **kw: object) -> bool:
        calls["n"] += 1
        if calls["n"] > 10:
            raise sqlite3.OperationalError("database or disk is full")
        return real(self, *args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(Store, "add_report", failing)
    s = _operation_scenario(None)
    result = await run_operation(s, tmp_path / "o", fleet=SimulatedFleet(s))
    # the ground stops loudly (issue 21 §4: INCOMPLETE with the reason), keeping the ten reports it stored
    assert result.ended_early is not None
    assert "the ground station failed" in result.ended_early and "disk is full" in result.ended_early
    assert calls["n"] > 10
