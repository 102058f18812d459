"""The bus against real brokers: mosquitto (started per test on a free loopback port) and embedded amqtt."""

from __future__ import annotations

import asyncio
import json
import shutil
import subprocess
import time
import tomllib
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import asdict, replace
from pathlib import Path

import aiomqtt
import numpy as np
import pytest

from aoa_rescue.aio import cancel_and_wait
from aoa_rescue.bus.broker import BrokerAddress, EmbeddedBroker, free_tcp_port
from aoa_rescue.bus.collector import Collector, Outcome
from aoa_rescue.bus.reporter import Reporter
from aoa_rescue.errors import ScenarioError
from aoa_rescue.plan.planning import plan_scenario
from aoa_rescue.plan.scenario import Scenario, load_scenario, parse_scenario
from aoa_rescue.report import ToaReport, estimate_topic, status_topic, toa_topic
from aoa_rescue.simulation.synthetic import EPOCH, synthetic_reports
from aoa_rescue.store import Store

from .brokers import MOSQUITTO, Mosquitto
from .certs import make_certs
from .linkutil import ROOT

needs_mosquitto = pytest.mark.skipif(
    MOSQUITTO is None, reason="mosquitto not installed (.ci/run installs it)"
)


@pytest.fixture(scope="module")
def trf() -> tuple[Scenario, list[ToaReport], dict[str, int]]:
    s = load_scenario(ROOT / "missions" / "single-trf.toml")
    tp = plan_scenario(s).teams[0]
    assert s.simulation.emitter is not None
    reports = synthetic_reports(tp.team, tp, s.simulation.emitter, s.simulation, np.random.default_rng(9))
    return s, reports, {tp.team.name: tp.stops}


@pytest.fixture
def mosquitto(tmp_path: Path) -> Mosquitto:
    if MOSQUITTO is None:
        pytest.skip("mosquitto not installed (.ci/run installs it)")
    m = Mosquitto(tmp_path)
    m.start()
    yield m  # type: ignore[misc]
    m.stop()


@asynccontextmanager
async def running(coro_fn: Callable[[], object]) -> AsyncIterator[asyncio.Task[None]]:
    task = asyncio.create_task(coro_fn())  # type: ignore[arg-type]
    try:
        yield task
    finally:
        await cancel_and_wait([task])


async def until(cond: Callable[[], bool], timeout_s: float = 10.0) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not cond():
        if loop.time() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.02)


OP = "synthetic"  # the operation id of synthetic_reports
T0 = EPOCH.timestamp()  # and the UTC time of its pulse 0


def collector(
    s: Scenario, store: Store, address: BrokerAddress, planned: dict[str, int], **kw: object
) -> Collector:
    """A collector for the synthetic operation (unsigned unless ``keys`` are given)."""
    args: dict[str, object] = {
        "op": OP,
        "started_s": T0,
        "keys": {},
        "allow_unsigned": True,
        "clock": lambda: T0 + 86_400,
    }
    return Collector(s, store, address, planned, **(args | kw))  # type: ignore[arg-type]


def reporters_for(s: Scenario, address: BrokerAddress) -> dict[str, Reporter]:
    t = s.teams[0]
    return {v.name: Reporter(address, OP, t.name, v.name) for v in t.vehicles}


async def _deliver_all(
    s: Scenario, reports: list[ToaReport], planned: dict[str, int], address: BrokerAddress, db: Path
) -> Collector:
    with Store(db) as store:
        col = collector(s, store, address, planned)
        async with running(col.run):
            await asyncio.wait_for(col.connected.wait(), 10)
            reps = reporters_for(s, address)
            tasks = [asyncio.create_task(r.run()) for r in reps.values()]
            try:
                for r in reports:
                    reps[r.vehicle].submit(r)
                await until(lambda: col.counts["accepted"] == len(reports), 20)
                await until(
                    lambda: col.estimate is not None and col.estimate.teams[0].stops_used == (0, 1, 2), 5
                )
            finally:
                await cancel_and_wait([*tasks])
        return col


@needs_mosquitto
async def test_reports_flow_through_mosquitto(
    mosquitto: Mosquitto, trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path
) -> None:
    s, reports, planned = trf
    col = await _deliver_all(s, reports, planned, mosquitto.address, tmp_path / "m.db")
    assert col.counts["rejected:malformed"] == 0
    with Store(tmp_path / "m.db") as store:
        assert store.count() == len(reports) and store.estimates("alpha")
    # the estimate is retained on the broker: a late subscriber gets it
    async with mosquitto.address.client("late", clean_session=True) as c:
        await c.subscribe(estimate_topic(OP, "alpha"), qos=1)
        async for m in c.messages:
            body = json.loads(m.payload)  # type: ignore[arg-type]
            assert body["team"] == "alpha" and body["stops_used"] == [0, 1, 2]
            break


async def test_reports_flow_through_the_embedded_broker(
    trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path
) -> None:
    s, reports, planned = trf
    async with EmbeddedBroker() as broker:
        col = await _deliver_all(s, reports, planned, broker.address, tmp_path / "e.db")
    assert col.counts["accepted"] == len(reports)


def test_collector_rejects_bad_input_by_reason_and_never_stops(
    trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path
) -> None:
    s, reports, planned = trf
    good = next(r for r in reports if r.role == "explorer")
    cr = next(r for r in reports if r.role == "center" and r.pulse == good.pulse)
    topic = toa_topic(OP, good.team, good.vehicle)
    cases = {
        "rejected:malformed": (topic, b"{oops"),
        "rejected:wrong_version": (topic, json.dumps(asdict(good) | {"v": 7}).encode()),
        "rejected:unknown_team": (toa_topic(OP, "zulu", "er1"), replace(good, team="zulu").to_json()),
        "rejected:unknown_vehicle": (toa_topic(OP, "alpha", "er9"), replace(good, vehicle="er9").to_json()),
        "rejected:stop_out_of_range": (topic, replace(good, stop=99, pulse=5000).to_json()),
        "rejected:topic_mismatch": (toa_topic(OP, "alpha", "er2"), good.to_json()),
        "rejected:impossible_toa": (
            topic,
            replace(good, pulse=cr.pulse, stop=good.stop, toa_ps=cr.toa_ps + 10**9, vehicle="er1").to_json(),
        ),
    }
    with Store(tmp_path / "r.db") as store:
        col = collector(s, store, BrokerAddress("127.0.0.1"), planned)
        assert col.handle(toa_topic(OP, cr.team, cr.vehicle), cr.to_json()) is Outcome.ACCEPTED
        for t, p in cases.values():
            assert col.handle(t, p) is Outcome.REJECTED
        assert col.handle(topic, good.to_json()) is Outcome.ACCEPTED
        assert col.handle(topic, good.to_json()) is Outcome.DUPLICATE
        for reason in cases:
            assert col.counts[reason] == 1, reason
        assert sum(store.rejection_counts().values()) == len(cases) and store.count() == 2


def test_signed_teams_reject_unsigned_and_bad_signatures(
    trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path
) -> None:
    s, reports, planned = trf
    key = bytes(range(32))
    r = reports[0]
    topic = toa_topic(OP, r.team, r.vehicle)
    with Store(tmp_path / "k.db") as store:
        col = collector(
            s, store, BrokerAddress("127.0.0.1"), planned, keys={"alpha": key}, allow_unsigned=False
        )
        assert col.handle(topic, r.to_json()) is Outcome.REJECTED
        assert col.handle(topic, r.signed(b"\0" * 32).to_json()) is Outcome.REJECTED
        assert col.handle(topic, r.signed(key).to_json()) is Outcome.ACCEPTED
        assert col.counts["rejected:unsigned"] == 1 and col.counts["rejected:bad_signature"] == 1


@needs_mosquitto
async def test_broker_restart_mid_mission_loses_nothing(
    mosquitto: Mosquitto, trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path
) -> None:
    s, reports, planned = trf
    half = len(reports) // 2
    with Store(tmp_path / "b.db") as store:
        col = collector(s, store, mosquitto.address, planned)
        async with running(col.run):
            await asyncio.wait_for(col.connected.wait(), 10)
            reps = reporters_for(s, mosquitto.address)
            tasks = [asyncio.create_task(r.run()) for r in reps.values()]
            try:
                for r in reports[:half]:
                    reps[r.vehicle].submit(r)
                await until(lambda: col.counts["accepted"] == half)
                mosquitto.stop()
                for r in reports[half:]:  # published while the broker is down: buffered in the vehicles
                    reps[r.vehicle].submit(r)
                await until(lambda: sum(r.pending for r in reps.values()) > 0, 5)
                mosquitto.start()
                await until(lambda: col.counts["accepted"] == len(reports), 30)
            finally:
                await cancel_and_wait([*tasks])
        assert store.count() == len(reports) and col.counts["reconnects"] >= 1


@needs_mosquitto
async def test_collector_restart_resumes_from_the_store(
    mosquitto: Mosquitto, trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path
) -> None:
    """Killed collector: reports sent meanwhile wait in its persistent session; none lost, none twice."""
    s, reports, planned = trf
    db = tmp_path / "c.db"
    half = len(reports) // 2
    reps = reporters_for(s, mosquitto.address)
    tasks = [asyncio.create_task(r.run()) for r in reps.values()]
    try:
        with Store(db) as store:
            col = collector(s, store, mosquitto.address, planned)
            async with running(col.run):
                await asyncio.wait_for(col.connected.wait(), 10)
                for r in reports[:half]:
                    reps[r.vehicle].submit(r)
                await until(lambda: col.counts["accepted"] == half)
        for r in reports[half:]:  # the collector is down now
            reps[r.vehicle].submit(r)
        await until(lambda: all(r.pending == 0 for r in reps.values()))
        for r in reports[:5]:  # and some repeats
            reps[r.vehicle].resend(r)
        with Store(db) as store:
            col2 = collector(s, store, mosquitto.address, planned)
            assert col2.counts["resumed"] == half
            async with running(col2.run):
                await until(lambda: col2.counts["accepted"] + half == len(reports), 20)
                await until(lambda: col2.counts["duplicate"] == 5)
            assert store.count() == len(reports)
    finally:
        await cancel_and_wait([*tasks])


@needs_mosquitto
async def test_vehicle_lost_mid_mission(
    mosquitto: Mosquitto, trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path
) -> None:
    """er2's link dies after stop 1: its last will says offline; the estimate uses what arrived."""
    s, reports, planned = trf
    kept = [r for r in reports if not (r.vehicle == "er2" and r.stop >= 1)]
    with Store(tmp_path / "v.db") as store:
        col = collector(s, store, mosquitto.address, planned)
        async with running(col.run):
            await asyncio.wait_for(col.connected.wait(), 10)
            reps = reporters_for(s, mosquitto.address)
            tasks = {n: asyncio.create_task(r.run()) for n, r in reps.items()}
            for r in kept:
                reps[r.vehicle].submit(r)
            await until(lambda: col.counts["accepted"] == len(kept), 20)
            await until(lambda: col.vehicle_status.get(("alpha", "er2")) == "online")
            reps["er2"]._pending.clear()
            client_task = tasks.pop("er2")
            # a crash: the connection ends without a DISCONNECT, so the broker sends the will
            await _kill_connection(mosquitto, client_id=reps["er2"].client_id)
            await until(lambda: col.vehicle_status.get(("alpha", "er2")) == "offline", 20)
            await cancel_and_wait([client_task, *tasks.values()])
            est = col.fuse_now().teams[0]
    assert est.stops_used == (0, 1, 2)  # er1 measured every stop; er2 only stop 1 (index 0)
    full = await _full_estimate(s, reports, planned)
    assert est.std_deg > full


async def _full_estimate(s: Scenario, reports: list[ToaReport], planned: dict[str, int]) -> float:
    from aoa_rescue.fusion.team import estimate_team

    return estimate_team(s.teams[0], reports, planned["alpha"]).std_deg


async def _kill_connection(mosquitto: Mosquitto, client_id: str) -> None:
    """Take over the client id: the broker drops the old connection, which (not a clean DISCONNECT) fires its will."""
    async with mosquitto.address.client(client_id, clean_session=True):
        await asyncio.sleep(0.3)


async def test_status_topic_is_retained_with_a_will(
    trf: tuple[Scenario, list[ToaReport], dict[str, int]],  # noqa: ARG001 - module fixture keeps ports apart
) -> None:
    async with EmbeddedBroker() as broker:
        rep = Reporter(broker.address, OP, "alpha", "er1")
        async with running(rep.run):
            await until(lambda: rep.connected)
            await asyncio.sleep(0.2)
            async with broker.address.client("watch", clean_session=True) as c:
                await c.subscribe(status_topic(OP, "alpha", "er1"), qos=1)
                async for m in c.messages:
                    assert json.loads(m.payload) == {"state": "online", "last_seq": 0} and m.retain  # type: ignore[arg-type]
                    break


def _tls_broker(tmp_path: Path) -> tuple[subprocess.Popen[bytes], int, Path]:
    """mosquitto with a self-signed CA, a server certificate for 127.0.0.1 and a password file."""
    d = tmp_path
    c = make_certs(d)
    run = lambda *a: subprocess.run(a, check=True, capture_output=True)  # noqa: E731
    (d / "passwd").write_text("")
    run("mosquitto_passwd", "-b", str(d / "passwd"), "gcs", "s3cret")
    port = free_tcp_port()
    conf = d / "tls.conf"
    # started as root, mosquitto drops to its own user, which cannot read pytest's private tmp dirs
    conf.write_text(
        f"user root\nlistener {port} 127.0.0.1\nallow_anonymous false\npassword_file {d / 'passwd'}\n"
        f"cafile {c['ca.pem']}\ncertfile {c['server.pem']}\nkeyfile {c['server.key']}\nlog_dest none\n"
    )
    assert MOSQUITTO is not None
    proc = subprocess.Popen(
        [MOSQUITTO, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    time.sleep(0.5)
    return proc, port, c["ca.pem"]


@pytest.mark.slow
@needs_mosquitto
@pytest.mark.skipif(
    shutil.which("openssl") is None or shutil.which("mosquitto_passwd") is None,
    reason="openssl and mosquitto_passwd are needed to make a TLS broker",
)
async def test_tls_and_password_to_a_real_broker(
    trf: tuple[Scenario, list[ToaReport], dict[str, int]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    s, reports, planned = trf
    proc, port, ca = _tls_broker(tmp_path)
    try:
        monkeypatch.setenv("AOA_MQTT_PASSWORD", "s3cret")
        good = BrokerAddress.parse(f"mqtts://127.0.0.1:{port}", "gcs", str(ca))
        col = await _deliver_all(s, reports, planned, good, tmp_path / "t.db")
        assert col.counts["accepted"] == len(reports)
        monkeypatch.setenv("AOA_MQTT_PASSWORD", "wrong")
        bad = BrokerAddress.parse(f"mqtts://127.0.0.1:{port}", "gcs", str(ca))
        with pytest.raises(aiomqtt.MqttError):
            async with bad.client("intruder", clean_session=True):
                pass
    finally:
        proc.terminate()
        proc.wait(10)


def test_bus_options_in_the_scenario() -> None:
    text = (ROOT / "missions" / "single-trf.toml").read_text()
    s = parse_scenario(
        tomllib.loads(
            text.replace(
                "[simulation]",
                '[bus]\nbroker = "mqtts://broker.local:8883"\n'
                'username = "gcs"\ntls_ca_file = "ca.crt"\nallow_unsigned = true\n\n[simulation]',
            ).replace("hover_s = 5", "hover_s = 5\ngnss_sigma_m = 0.05\nclock_offset_sigma_m = 0.1"),
        )
    )
    assert (s.bus.username, s.bus.tls_ca_file) == ("gcs", "ca.crt")
    assert (s.teams[0].gnss_sigma_m, s.teams[0].clock_offset_sigma_m) == (0.05, 0.1) and s.bus.allow_unsigned
    with pytest.raises(ScenarioError, match=r"simulation\.toa_sigma_m: moved to team\[\]\.dtoa_sigma_m"):
        parse_scenario(tomllib.loads(text.replace("[simulation]", "[simulation]\ntoa_sigma_m = 0.38")))
    with pytest.raises(ScenarioError, match=r"bus\.allow_unsigned: must be true or false"):
        parse_scenario(
            tomllib.loads(text.replace("[simulation]", '[bus]\nallow_unsigned = "yes"\n\n[simulation]'))
        )
    block = "[[team]]" + text.split("[[team]]")[1].split("[simulation]")[0]
    twin = text.replace(block, block.replace('"alpha"', '"a_b"') + block.replace('"alpha"', '"a-b"'))
    with pytest.raises(ScenarioError, match=r"'a-b' and 'a_b' would share the key \$AOA_REPORT_KEY_A_B"):
        parse_scenario(tomllib.loads(twin))
    with pytest.raises(ScenarioError, match=r"bus\.username: needs a named broker"):
        parse_scenario(tomllib.loads(text.replace("[simulation]", '[bus]\nusername = "x"\n\n[simulation]')))
