"""Benchmark: reports per second through mosquitto into the collector, against a bare aiomqtt subscriber.

Throughput: N reports are queued at a local mosquitto for a persistent (offline) session; then the
consumer connects and the time to drain them is measured: a bare aiomqtt subscriber that only counts,
and the collector that validates, stores (SQLite) and fuses each. Latency: reports are published stop by
stop; the time from a stop's last report to the first published estimate that includes that stop, p99.
Last line: ``bare_per_s=… collector_per_s=… ratio=… p99_latency_ms=…``. Needs ``mosquitto`` on PATH.
"""

from __future__ import annotations

import asyncio
import collections
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

from aoa_rescue.aio import cancel_and_wait
from aoa_rescue.bus.broker import BrokerAddress, free_tcp_port
from aoa_rescue.bus.collector import Collector
from aoa_rescue.plan.planning import plan_scenario
from aoa_rescue.plan.scenario import Scenario, parse_scenario
from aoa_rescue.report import ToaReport, toa_topic
from aoa_rescue.simulation.synthetic import EPOCH, synthetic_reports
from aoa_rescue.store import Store

ROOT = Path(__file__).resolve().parents[1]
STOPS = 60
KEY = bytes(range(32))


def scenario() -> Scenario:
    text = (
        (ROOT / "missions" / "single-trf.toml")
        .read_text()
        .replace("target_std_deg = 1.0", f"stops = {STOPS}")
    )
    data = tomllib.loads(text)
    data["safety"] = {"geofence_radius_m": 5000.0, "endurance_s": 1e6}
    return parse_scenario(data, name="bench")


def make_collector(
    s: Scenario, store: Store, address: BrokerAddress, planned: dict[str, int], fuse_interval_s: float
) -> Collector:
    """The collector on the synthetic operation, signatures checked (the reports are signed with KEY)."""
    return Collector(
        s,
        store,
        address,
        planned,
        op="synthetic",
        started_s=EPOCH.timestamp(),
        keys={"alpha": KEY},
        clock=lambda: EPOCH.timestamp() + 1e6,
        fuse_interval_s=fuse_interval_s,
    )


def mosquitto(workdir: Path) -> tuple[subprocess.Popen[bytes], BrokerAddress]:
    exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    port = free_tcp_port()
    conf = workdir / "m.conf"
    conf.write_text(
        f"listener {port} 127.0.0.1\nallow_anonymous true\nmax_queued_messages 0\nlog_dest none\n"
    )
    proc = subprocess.Popen([exe, "-c", str(conf)])
    time.sleep(0.5)
    return proc, BrokerAddress("127.0.0.1", port)


async def publish_all(address: BrokerAddress, reports: list[ToaReport]) -> None:
    async with address.client("bench-pub", clean_session=True) as c:
        for i in range(0, len(reports), 200):
            await asyncio.gather(
                *(
                    c.publish(toa_topic(r.op, r.team, r.vehicle), r.to_json(), qos=1)
                    for r in reports[i : i + 200]
                )
            )


async def bare(address: BrokerAddress, reports: list[ToaReport]) -> float:
    async with address.client("bench-bare", clean_session=False) as c:
        await c.subscribe("aoa/v2/+/+/+/toa", qos=1)
    await publish_all(address, reports)
    n = 0
    t0 = time.perf_counter()
    async with address.client("bench-bare", clean_session=False) as c:
        async for _ in c.messages:
            n += 1
            if n == len(reports):
                break
    return len(reports) / (time.perf_counter() - t0)


async def collector(address: BrokerAddress, s: Scenario, reports: list[ToaReport], db: Path) -> float:
    planned = {s.teams[0].name: STOPS}
    with Store(db) as store:
        col = make_collector(s, store, address, planned, 0.1)
        task = asyncio.create_task(col.run())
        await asyncio.wait_for(col.connected.wait(), 10)
        await cancel_and_wait([task])
    await publish_all(address, reports)
    with Store(db) as store:
        col = make_collector(s, store, address, planned, 0.1)
        t0 = time.perf_counter()
        task = asyncio.create_task(col.run())
        while col.counts["accepted"] < len(reports):
            await asyncio.sleep(0.005)
        rate = len(reports) / (time.perf_counter() - t0)
        await cancel_and_wait([task])
    return rate


async def latency(address: BrokerAddress, s: Scenario, reports: list[ToaReport], db: Path) -> list[float]:
    planned = {s.teams[0].name: STOPS}
    by_stop: dict[int, list[ToaReport]] = {}
    for r in reports:
        by_stop.setdefault(r.stop if r.role == "explorer" else -1, []).append(r)
    cr = {r.pulse: r for r in by_stop.pop(-1)}
    lat: list[float] = []
    with Store(db) as store:
        col = make_collector(s, store, address, planned, 0.02)
        seen: dict[int, float] = {}
        want: dict[int, int] = {}  # stop → its reports (ERs' and the CR's of their pulses)

        def on_est(est: object) -> None:
            # the first estimate that uses stop k once every report of it is stored: a fusion of part of
            # the stop (it can come before the last PUBACK) does not count, so no latency is negative
            stored = collections.Counter(r.stop for r in col.reports if r.role == "explorer")
            for k in getattr(est, "teams")[0].stops_used:  # noqa: B009
                if k in want and stored[k] >= want[k]:
                    seen.setdefault(k, time.perf_counter())

        col.on_estimate = on_est
        task = asyncio.create_task(col.run())
        await asyncio.wait_for(col.connected.wait(), 10)
        async with address.client("bench-live", clean_session=True) as c:
            for k in sorted(by_stop):
                batch = by_stop[k] + [cr[r.pulse] for r in by_stop[k] if r.vehicle == "er1"]
                want[k] = len(by_stop[k])
                t_sent = time.perf_counter()  # the stop's reports all leave now (published concurrently)
                await asyncio.gather(
                    *(c.publish(toa_topic(r.op, r.team, r.vehicle), r.to_json(), qos=1) for r in batch)
                )
                deadline = time.perf_counter() + 30
                while k not in seen:
                    assert time.perf_counter() < deadline, f"no estimate of stop {k} within 30 s"
                    await asyncio.sleep(0.001)
                lat.append(seen[k] - t_sent)
        await cancel_and_wait([task])
    return lat


async def main() -> None:
    s = scenario()
    tp = plan_scenario(s).teams[0]
    assert s.simulation.emitter is not None
    made = synthetic_reports(tp.team, tp, s.simulation.emitter, s.simulation, np.random.default_rng(1))
    reports = [r.signed(KEY) for r in made]
    with tempfile.TemporaryDirectory() as d:
        proc, address = mosquitto(Path(d))
        try:
            b = await bare(address, reports)
            c = await collector(address, s, reports, Path(d) / "c.db")
            lat = await latency(address, s, reports, Path(d) / "l.db")
        finally:
            proc.terminate()
            proc.wait()
    p99 = float(np.percentile(np.array(lat) * 1000, 99))
    print(
        f"{len(reports)} reports: bare aiomqtt subscriber {b:,.0f}/s, collector (validate + store + fuse) "
        f"{c:,.0f}/s, ratio {c / b:.2f}; stop → estimate latency p50 {np.median(lat) * 1000:.1f} ms, "
        f"p99 {p99:.1f} ms over {len(lat)} stops"
    )
    print(f"bare_per_s={b:.0f} collector_per_s={c:.0f} ratio={c / b:.2f} p99_latency_ms={p99:.1f}")


if __name__ == "__main__":
    sys.exit(asyncio.run(main()))
