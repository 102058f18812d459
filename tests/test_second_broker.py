"""Issue 23 §3: the bus against a second broker built to cluster, RabbitMQ 3.10's MQTT plugin (Debian's
``rabbitmq-server``, every listener on 127.0.0.1). What the operation needs of a broker: QoS 1 acknowledged
after storing, a persistent session queueing for a collector that is down, retained claims, statuses and
estimates, last wills, and a restart that loses nothing. Where RabbitMQ differs (no retained message for a
wildcard subscription), the collector subscribes each vehicle's status by name and an agent is given the
operation (``--op``): the last test pins that difference, as ``docs/field.md`` says it."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from aoa_rescue.aio import cancel_and_wait
from aoa_rescue.onboard.claims import find_operation
from aoa_rescue.plan.scenario import Scenario
from aoa_rescue.report import ToaReport, estimate_topic, ground_status_topic
from aoa_rescue.store import Store

from .brokers import RABBITMQ_SERVER, RabbitMQ
from .linkutil import ROOT
from .test_bus import OP, collector, reporters_for, running, trf, until

__all__ = ["trf"]  # the module fixture, shared with test_bus

pytestmark = [
    pytest.mark.slow,
    pytest.mark.timeout(300),
    pytest.mark.skipif(
        RABBITMQ_SERVER is None, reason="rabbitmq-server not installed (make test-all installs it)"
    ),
]

Trf = tuple[Scenario, list[ToaReport], dict[str, int]]


@pytest.fixture(scope="module")
def rabbit(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RabbitMQ]:
    """One node for the module (it boots in about 10 s); the restart test stops and starts it."""
    node = RabbitMQ(tmp_path_factory.mktemp("rabbitmq"))
    node.start()
    try:
        yield node
    finally:
        node.close()


async def test_reports_flow_and_the_estimate_is_retained(rabbit: RabbitMQ, trf: Trf, tmp_path: Path) -> None:
    s, reports, planned = trf
    with Store(tmp_path / "r.db") as store:
        col = collector(s, store, rabbit.address, planned)
        async with running(col.run):
            await asyncio.wait_for(col.connected.wait(), 10)
            reps = reporters_for(s, rabbit.address)
            tasks = [asyncio.create_task(r.run()) for r in reps.values()]
            try:
                for r in reports:
                    reps[r.vehicle].submit(r)
                await until(lambda: col.counts["accepted"] == len(reports), 30)
                await until(
                    lambda: col.estimate is not None and col.estimate.teams[0].stops_used == (0, 1, 2)
                )
                await until(lambda: bool(store.estimates("alpha")), 10)
            finally:
                await cancel_and_wait(tasks)
        assert store.count() == len(reports) and col.counts["duplicate"] == 0
    async with rabbit.address.client("late-subscriber", clean_session=True) as c:  # retained, exact topic
        await c.subscribe(estimate_topic(OP, "alpha"), qos=1)
        async with asyncio.timeout(10):
            async for m in c.messages:
                body = json.loads(m.payload)  # type: ignore[arg-type]
                assert m.retain and body["team"] == "alpha" and body["stops_used"] == [0, 1, 2]
                break


async def test_a_collector_down_finds_every_report_in_its_session(
    rabbit: RabbitMQ, trf: Trf, tmp_path: Path
) -> None:
    """QoS 1 acknowledged after storing, a persistent session: reports sent while the collector is down
    wait in its durable queue; after the restart none is lost and none stored twice."""
    s, reports, planned = trf
    db, half = tmp_path / "c.db", len(reports) // 2
    reps = reporters_for(s, rabbit.address)
    tasks = [asyncio.create_task(r.run()) for r in reps.values()]
    try:
        with Store(db) as store:
            col = collector(s, store, rabbit.address, planned)
            async with running(col.run):
                await asyncio.wait_for(col.connected.wait(), 10)
                for r in reports[:half]:
                    reps[r.vehicle].submit(r)
                await until(lambda: col.counts["accepted"] == half, 30)
        for r in reports[half:]:  # the collector is down now: the broker acknowledges and queues
            reps[r.vehicle].submit(r)
        await until(lambda: all(r.pending == 0 for r in reps.values()), 30)
        for r in reports[:5]:  # and some repeats
            reps[r.vehicle].resend(r)
        with Store(db) as store:
            col2 = collector(s, store, rabbit.address, planned)
            async with running(col2.run):
                await until(lambda: col2.counts["accepted"] + half == len(reports), 30)
                await until(lambda: col2.counts["duplicate"] == 5, 10)
            assert store.count() == len(reports)
    finally:
        await cancel_and_wait(tasks)


async def test_statuses_retained_for_a_late_ground_and_wills_on_a_crash(
    rabbit: RabbitMQ, trf: Trf, tmp_path: Path
) -> None:
    """The agents are up before the ground: their retained statuses reach it at once (each by its own
    topic). Then a vehicle process is SIGKILLed mid-flight: each of its connections' wills, ``offline``."""
    s, _, planned = trf
    reps = reporters_for(s, rabbit.address)
    tasks = [asyncio.create_task(r.run()) for r in reps.values()]
    with Store(tmp_path / "s.db") as store:
        try:
            await until(lambda: all(r.connected for r in reps.values()), 10)
            await asyncio.sleep(0.5)  # their statuses published and retained
            col = collector(s, store, rabbit.address, planned)
            async with running(col.run):
                await until(lambda: all(col.vehicle_status.get(("alpha", v)) == "online" for v in reps), 10)
        finally:
            await cancel_and_wait(tasks)
        scenario = ROOT / "missions" / "single-trf.toml"
        cmd = [
            sys.executable,
            "-m",
            "tests.publisher",
            str(scenario),
            str(rabbit.port),
            OP,
            str(tmp_path / "acked"),
        ]
        col = collector(s, store, rabbit.address, planned)
        async with running(col.run):
            await asyncio.wait_for(col.connected.wait(), 10)
            proc = subprocess.Popen([*cmd, "--period-s", "0.5"], cwd=ROOT)
            try:
                await until(lambda: col.counts["accepted"] >= 3, 30)  # flying, every vehicle online
                assert all(col.vehicle_status.get(("alpha", v)) == "online" for v in reps)
                proc.send_signal(signal.SIGKILL)
                proc.wait(10)
                await until(lambda: all(col.vehicle_status.get(("alpha", v)) == "offline" for v in reps), 20)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait(10)


async def test_a_broker_restart_loses_nothing(rabbit: RabbitMQ, trf: Trf, tmp_path: Path) -> None:
    s, reports, planned = trf
    half = len(reports) // 2
    with Store(tmp_path / "b.db") as store:
        col = collector(s, store, rabbit.address, planned)
        async with running(col.run):
            await asyncio.wait_for(col.connected.wait(), 10)
            reps = reporters_for(s, rabbit.address)
            tasks = [asyncio.create_task(r.run()) for r in reps.values()]
            try:
                for r in reports[:half]:
                    reps[r.vehicle].submit(r)
                await until(lambda: col.counts["accepted"] == half, 30)
                rabbit.stop()
                for r in reports[half:]:  # published while the broker is down: buffered in the vehicles
                    reps[r.vehicle].submit(r)
                await until(lambda: sum(r.pending for r in reps.values()) > 0, 5)
                rabbit.start()
                await until(lambda: col.counts["accepted"] == len(reports), 60)
            finally:
                await cancel_and_wait(tasks)
        assert store.count() == len(reports) and col.counts["reconnects"] >= 1


async def test_the_claim_is_found_by_its_operation_not_by_a_wildcard(
    rabbit: RabbitMQ, trf: Trf, tmp_path: Path
) -> None:
    """The ground's retained claim: an agent given the operation (``--op``) finds it, its base time
    included; one looking for any operation (a wildcard) is given no retained message by RabbitMQ, so it
    waits (bounded here): the difference ``docs/field.md`` tells the field to meet with ``--op``."""
    s, _, planned = trf
    with Store(tmp_path / "k.db") as store:
        col = collector(s, store, rabbit.address, planned)
        async with running(col.run):
            await asyncio.wait_for(col.connected.wait(), 10)
            op, started = await find_operation(rabbit.address, OP, timeout_s=10)
            assert op == OP and started == col.started_s
            with pytest.raises(TimeoutError, match="no ground station claims"):
                await find_operation(rabbit.address, None, timeout_s=3)
    # the ground stepped down: its claim stays retained, offline (an agent does not join it)
    async with rabbit.address.client("claim-reader", clean_session=True) as c:
        await c.subscribe(ground_status_topic(OP), qos=1)
        async with asyncio.timeout(10):
            async for m in c.messages:
                assert m.retain and json.loads(m.payload)["state"] == "offline"  # type: ignore[arg-type]
                break
