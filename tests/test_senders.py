"""What a broker client, a radio peer or a receiver sends cannot stop the operation or change its answer
(issue 19): each case here raised, hung or was believed on main (9581009); now it is a counted rejection.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
from collections.abc import AsyncIterator
from dataclasses import replace
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rich.console import Console
from scipy import stats

from aoa_rescue.aio import cancel_and_wait
from aoa_rescue.bus.broker import EmbeddedBroker
from aoa_rescue.bus.collector import Collector, GroundConflictError, Outcome, check_claim
from aoa_rescue.bus.reporter import status_payload
from aoa_rescue.onboard.receivers import DW1000_TICK_PS, T0_PS, Arrival, SerialReceiver, TickClock
from aoa_rescue.onboard.track import Sample
from aoa_rescue.plan.scenario import load_scenario
from aoa_rescue.report import control_sig, ground_status_topic, resend_topic, sign_claim, status_topic
from aoa_rescue.science.timing import arrival_weights, timing_factor
from aoa_rescue.simulation.serial_receiver import PpsTruth, serial_lines
from aoa_rescue.store import Store

from .brokers import MOSQUITTO, Mosquitto
from .linkutil import ROOT
from .test_onboard_parts import _agent, _m

KEY = b"k" * 32
OP = "20261217-120000-abcdef"
PPS_TICKS = round(1e12 / DW1000_TICK_PS)  # ticks per GNSS second of a perfect DW1000 clock
WRAP = 1 << 40


# --- the agent: resend requests -------------------------------------------------------------------


def test_a_resend_request_with_huge_numbers_is_refused_not_fatal(tmp_path: Path) -> None:
    """H2: ``{"first": 1e999, "last": 1}`` raised OverflowError before the signature check and ended the
    agent; any value that is not a whole number of reports is refused and counted."""
    a: Any = _agent(tmp_path)
    a.cfg = replace(a.cfg, key=KEY)
    for p in range(1, 4):
        a.outbox.add(_m(p))
    mine = resend_topic(a.op, a.cfg.team.name, a.cfg.vehicle.name)
    for raw in (
        b'{"first": 1e999, "last": 1}',
        b'{"first": -5, "last": 2}',
        b'{"first": true, "last": 2}',
        b'{"first": 3, "last": 1}',
        b'{"first": 9007199254740993, "last": 2}',
        b"[]",
        b"\xff" * 50,
    ):
        a._resend(raw)
    assert a.state.refused_requests == 7
    body = {"first": 1, "last": 3, "id": "r1", "t": 1_800_000_000.0}
    a._resend(json.dumps(body | {"sig": control_sig(KEY, mine, body)}).encode())
    assert a.reporter.pending == 3


def test_replayed_resend_requests_queue_nothing_twice_and_are_rate_limited(tmp_path: Path) -> None:
    """M1: 2,000 replays of one captured request grew the agent by 46 MB and put 3,472 duplicates on the
    bus in 10 s. A captured request is served once (its id), a stale one never (its time against the
    vehicle's GNSS time), a report still queued is not queued again, and requests beyond the rate are
    refused."""
    from aoa_rescue.onboard.resend import RESEND_WINDOW_S

    a: Any = _agent(tmp_path)
    a.cfg = replace(a.cfg, key=KEY)
    for p in range(1, 101):
        a.outbox.add(_m(p))
    mine = resend_topic(a.op, a.cfg.team.name, a.cfg.vehicle.name)

    def request(i: int, t: float = 1_800_000_000.0) -> bytes:
        body = {"first": 1, "last": 100, "id": f"req{i}", "t": t}
        return json.dumps(body | {"sig": control_sig(KEY, mine, body)}).encode()

    captured = request(0)
    for _ in range(2000):
        a._resend(captured)
    assert a.reporter.pending == 100 and a.state.refused_requests == 1999  # served once
    for i in range(1, 2001):  # 2,000 genuine, distinct requests for what is already queued
        a._resend(request(i))
    assert a.reporter.pending == 100  # each report once, however often it was asked for
    assert a.reporter.skipped_resends > 0 and a.state.refused_requests >= 1999 + 2000 - 41  # the rate
    a.time.update(int(1_800_000_000.0 * 1e6), 10_000)  # the agent now knows GNSS time
    a.track.add(Sample(10_000, 46.5, 6.5, 30.0))
    before = a.state.refused_requests
    a._resend(request(5000, t=1_800_000_000.0 - RESEND_WINDOW_S - 1))  # captured long ago
    assert a.state.refused_requests == before + 1


# --- the agent: arrivals, receiver lines, GNSS time -----------------------------------------------


def test_an_invalid_arrival_is_dropped_and_those_behind_it_are_measured(tmp_path: Path) -> None:
    """An arrival with pulse < 0 (or a ToA before the base) stayed at the head of the pending list and
    raised at every position sample: nothing behind it was measured."""
    from aoa_rescue.onboard.stops import MissionCopy
    from aoa_rescue.plan.missions.items import Frame, MavCmd, MissionItem, e7

    a: Any = _agent(tmp_path, "replay:x")
    lat0, lon0 = 46.5190, 6.5670
    wp = MissionItem(
        MavCmd.NAV_WAYPOINT, Frame.GLOBAL_RELATIVE_ALT, 5.0, lat_e7=e7(lat0), lon_e7=e7(lon0), alt_m=30.0
    )
    a.autopilot.mission = MissionCopy({3: 0}, [wp, wp, wp, wp])
    a.autopilot.current_seq = 3
    a.time.update(int(a.base_s * 1e6), 10_000)
    for k in range(30):  # hovering at the stop for 6 s
        a.track.add(Sample(10_000 + k * 200, lat0, lon0, 30.0))
    a.hear(Arrival(-1, a.base_s + 1.0, 10**12))
    a.hear(Arrival(1, a.base_s + 1.0, -5))
    a.hear(Arrival(2, float("nan"), 3 * 10**12))
    for p in (2, 3, 4):
        a.hear(Arrival(p, a.base_s + p, 10**12 + p * 10**12))
    assert a.state.invalid_arrivals == 3
    assert [r.pulse for r in a.outbox.range(1, 10)] == [2, 3, 4]


def test_tick_unwrap_is_a_signed_modular_difference() -> None:
    """A reading a few ticks earlier than the last, across a wrap, stays a few ticks earlier (on main it
    landed a whole period, 17.2 s, ahead and every later reading stayed shifted)."""
    clock = TickClock()
    assert clock.unwrap(WRAP - 10) == WRAP - 10
    assert clock.unwrap(5) == WRAP + 5  # forward across the wrap
    assert clock.unwrap(WRAP - 3) == WRAP - 3  # 8 ticks earlier, back across the wrap
    assert clock.unwrap(20) == WRAP + 20


def test_sync_pairs_must_advance_at_a_plausible_rate() -> None:
    """Two SYNC lines with the same tick count ended the agent (ZeroDivisionError); a pair whose seconds
    do not advance, or whose rate is off nominal by more than 100 ppm, is refused and counted."""
    rx = SerialReceiver(base_unix_s=1_800_000_000.0)
    t0, s0 = 1_000_000, 1_800_000_001
    rx.feed(f"SYNC {t0} {s0}")
    rx.feed(f"SYNC {t0} {s0 + 1}")  # the same ticks
    rx.feed(f"SYNC {t0 + PPS_TICKS} {s0}")  # the same second
    rx.feed(f"SYNC {t0 + 2 * PPS_TICKS} {s0 + 1}")  # twice the rate
    assert rx.bad_syncs == 3 and not rx.clock.ready
    rx.feed(f"SYNC {t0 + PPS_TICKS + 300} {s0 + 1}")  # 4.7 ppm: a real crystal
    assert rx.clock.ready and rx.bad_syncs == 3
    a = rx.feed(f"RX 7 {t0 + PPS_TICKS // 2}")
    assert a is not None and a.pulse == 7 and abs(a.unix_s - (s0 + 0.5)) < 1e-6
    assert rx.feed(f"RX -3 {t0 + PPS_TICKS // 2}") is None and rx.invalid == 1


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.tuples(st.just("SYNC"), st.integers(-5, 2**41), st.integers(-5, 2**40)),
            st.tuples(  # with the PPS's qErr (ps), any size and sign, or not a number
                st.just("SYNC"),
                st.integers(-5, 2**41),
                st.integers(-5, 2**40),
                st.one_of(st.integers(-(2**63), 2**63), st.floats(), st.text(max_size=6)),
            ),
            st.tuples(st.just("RX"), st.integers(-5, 2**33), st.integers(-5, 2**41)),
            st.tuples(st.text(max_size=12), st.text(max_size=12), st.text(max_size=12)),
        ),
        max_size=60,
    )
)
def test_any_receiver_lines_are_taken_or_counted_never_raised(lines: list[tuple[Any, ...]]) -> None:
    """Jittered, backward, repeated, gapped and garbage lines: the driver never raises, and every arrival
    it makes could be a measurement."""
    rx = SerialReceiver(base_unix_s=1_800_000_000.0)
    seen = 0
    for parts in lines:
        a = rx.feed(" ".join(str(x) for x in parts))
        seen += 1
        if a is not None:
            assert a.pulse >= 0 and a.toa_ps > 0
    assert rx.ignored + rx.unsynced + rx.bad_syncs + rx.invalid <= seen


def test_a_jittered_pps_maps_arrivals_within_the_jitter() -> None:
    """SYNC edges ±20 ns off (a timing receiver's PPS), with readings reordered a little across the wrap:
    each arrival is placed within the jitter of its true instant."""
    import random

    rng = random.Random(19)
    rx = SerialReceiver(base_unix_s=1_800_000_000.0)
    start = WRAP - 3 * PPS_TICKS  # the counter wraps during the run
    for s in range(6):
        jitter = round(rng.uniform(-20e3, 20e3) / DW1000_TICK_PS)
        rx.feed(f"SYNC {(start + s * PPS_TICKS + jitter) % WRAP} {1_800_000_001 + s}")
        for q in (0.25, 0.5, 0.75):
            ticks = (start + round((s + q) * PPS_TICKS)) % WRAP
            a = rx.feed(f"RX {s * 4 + int(q * 4)} {ticks}")
            if s == 0:
                assert a is None  # one edge: not synchronised yet
                continue
            assert a is not None
            assert abs(Fraction(a.unix_s) - (1_800_000_001 + s + Fraction(q))) < Fraction(1, 10**7)
    assert rx.bad_syncs == 0


async def test_no_measuring_while_gnss_time_is_lost(tmp_path: Path) -> None:
    """After GNSS time is lost the agent said "not measuring" and went on measuring with the stale pairing;
    now the pulses of that time are counted, not measured."""
    a: Any = _agent(tmp_path)
    a.autopilot.last_time_s = asyncio.get_running_loop().time() - 6.0  # SYSTEM_TIME stopped 6 s ago
    assert a.autopilot.time_lost()
    a.time.update(int(a.base_s * 1e6), 10_000)
    a.track.add(Sample(10_000, 46.519, 6.567, 30.0))
    a.track.add(Sample(13_000, 46.519, 6.567, 30.0))
    a._make_receiver()
    a._heard_until = a.base_s
    a._process()
    assert a.state.no_time >= 2 and a.state.measured == 0


# --- the ground: statuses, claims, the fusion task ------------------------------------------------


async def test_a_forged_retained_claim_does_not_stop_the_ground() -> None:
    """H3: anyone on the broker published an unsigned retained ``online`` claim as the ground: the ground
    stopped on its next reconnect and ``collect --op`` was refused as long as it was retained. A claim no
    team key signed is ignored; a genuine one from another ground station still refuses."""
    async with EmbeddedBroker() as broker:
        topic = ground_status_topic(OP)
        forged = {"state": "online", "pid": 1, "host": "elsewhere", "token": "x"}
        async with broker.address.client("attacker", clean_session=True) as c:
            await c.publish(topic, json.dumps(forged).encode(), qos=1, retain=True)
        await check_claim(broker.address, OP, "mine", {"alpha": KEY})  # ignored: nobody's key signed it
        genuine = sign_claim(topic, forged, {"alpha": KEY})
        async with broker.address.client("other-ground", clean_session=True) as c:
            await c.publish(topic, json.dumps(genuine).encode(), qos=1, retain=True)
        with pytest.raises(GroundConflictError):
            await check_claim(broker.address, OP, "mine", {"alpha": KEY})


async def test_the_fusion_failing_is_said_and_collection_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The collector's fusion task died silently on an exception and the estimate froze; now the failure is
    an ERROR in the event log, counted, and the next report is fused again."""
    from aoa_rescue.bus import collector as collector_module

    sc = load_scenario(ROOT / "missions" / "single-trf.toml")
    said: list[tuple[str, str]] = []
    real = collector_module.fuse
    calls = {"n": 0}

    def flaky(*args: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("a bug in the fusion")
        return real(*args)

    monkeypatch.setattr(collector_module, "fuse", flaky)
    async with EmbeddedBroker() as broker:
        with Store(tmp_path / "s.db") as store:
            col = Collector(
                sc, store, broker.address, {"alpha": 3}, op=OP, started_s=0.0, keys={"alpha": KEY},
                on_event=lambda lv, tx: said.append((lv, tx)),
            )  # fmt: skip
            task = asyncio.create_task(col.run())
            try:
                await asyncio.wait_for(col.connected.wait(), 10)
                col.intake.dirty = True
                await _until(lambda: col.counts["fusion_failed"] == 1)
                col.intake.dirty = True
                await _until(lambda: calls["n"] >= 2 and col.estimate is not None)
                assert not task.done()
            finally:
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)
    assert any(lv == "error" and "the fusion failed" in tx for lv, tx in said)


async def test_collect_asks_for_what_it_misses_and_says_so(tmp_path: Path) -> None:
    """M3: ``aoa-rescue collect`` never asked agents to resend and never reported gaps. A vehicle's signed
    status announces 5 reports the store lacks: the collector alone asks for them and says how many."""
    from aoa_rescue.cli import collect as collect_cmd

    sc = load_scenario(ROOT / "missions" / "single-trf.toml")
    out = Console(file=open(tmp_path / "out.txt", "w"), width=200)  # noqa: SIM115
    async with EmbeddedBroker() as broker:
        with Store(tmp_path / "s.db") as store:
            col = Collector(
                sc, store, broker.address, {"alpha": 3}, op=OP, started_s=0.0, keys={"alpha": KEY}
            )
            asked: list[dict[str, Any]] = []

            async def watch() -> None:
                async with broker.address.client("watch", clean_session=True) as c:
                    await c.subscribe(resend_topic(OP, "alpha", "er1"), qos=1)
                    async for m in c.messages:
                        asked.append(json.loads(bytes(m.payload)))  # type: ignore[arg-type]

            watcher = asyncio.create_task(watch())
            run = asyncio.create_task(collect_cmd._collect(col, out, recover_every_s=0.3))
            try:
                await asyncio.wait_for(col.connected.wait(), 10)
                topic = status_topic(OP, "alpha", "er1")
                async with broker.address.client("er1", clean_session=True) as c:
                    await c.publish(
                        topic, status_payload("online", 5, key=KEY, topic=topic), qos=1, retain=True
                    )
                await _until(lambda: bool(asked))
            finally:
                for t in (run, watcher):
                    t.cancel()
                await asyncio.gather(run, watcher, return_exceptions=True)
    out.file.close()
    assert asked[0]["first"] == 1 and asked[0]["last"] == 5 and "sig" in asked[0]
    assert "alpha/er1: 5 of 5 reports missing, asked again" in (tmp_path / "out.txt").read_text()


async def _until(cond: Any, timeout_s: float = 10.0) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not cond():
        assert loop.time() < deadline, "condition not met in time"
        await asyncio.sleep(0.02)


# --- MAVLink peers ----------------------------------------------------------------------------------


async def test_a_raising_handler_drops_no_other_message_and_a_spoofer_takes_no_vehicle() -> None:
    """A link handler that raised dropped the rest of its datagram's messages (on TCP the link flapped);
    any UDP sender with a vehicle's system id in a HEARTBEAT took over that vehicle's return address. Now
    the handler's error is counted, the other handlers see every message, the live vehicle keeps its
    address, and senders of garbage never become peers."""
    import socket

    from aoa_rescue.link.transport import MavEndpoint

    from .linkutil import free_udp_port

    port = free_udp_port()
    ground = await MavEndpoint(f"udpin:127.0.0.1:{port}", sysid=255).open()
    vehicle = await MavEndpoint(f"udpout:127.0.0.1:{port}", sysid=7, compid=1).open()
    spoofer = await MavEndpoint(f"udpout:127.0.0.1:{port}", sysid=7, compid=1).open()
    seen: list[str] = []

    def broken(_msg: Any) -> None:
        raise RuntimeError("a bug in one handler")

    ground.add_handler(broken)
    ground.add_handler(lambda m: seen.append(m.get_type()))
    try:
        beat = vehicle.mav.heartbeat_encode(2, 3, 0, 0, 4)
        for _ in range(3):
            vehicle.send(beat)
        await _until(lambda: seen.count("HEARTBEAT") == 3)
        assert ground.stats.handler_errors == 3
        home = ground._addr_of[7]
        spoofer.send(spoofer.mav.heartbeat_encode(2, 3, 0, 0, 4))
        await _until(lambda: seen.count("HEARTBEAT") == 4)
        assert ground._addr_of[7] == home and ground.stats.rebinds_refused == 1
        junk = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(20)]
        for s in junk:
            s.sendto(b"\x00garbage" * 10, ("127.0.0.1", port))
        vehicle.send(beat)  # the positive event: the link has read every datagram sent before it
        await _until(lambda: seen.count("HEARTBEAT") == 5)
        assert len(ground._peers) == 2 and ground.stats.bad_data >= 0
        for s in junk:
            s.close()
    finally:
        for link in (ground, vehicle, spoofer):
            link.close()


# --- every topic fuzzed -----------------------------------------------------------------------------

TOPIC_KINDS = ("toa", "status")
JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


SCENARIO = load_scenario(ROOT / "missions" / "single-trf.toml")


@settings(max_examples=150, deadline=None)
@given(
    vehicle=st.sampled_from(["cr", "er1", "er2", "x", ""]),
    kind=st.sampled_from(TOPIC_KINDS),
    payload=st.one_of(st.binary(max_size=300), JSON.map(lambda v: json.dumps(v).encode())),
    qos=st.sampled_from([0, 1]),
)
def test_any_message_on_any_topic_is_taken_or_counted(
    vehicle: str, kind: str, payload: bytes, qos: int
) -> None:
    """Any bytes and any JSON on a vehicle's report or status topic (QoS 0 or 1): the ground never raises,
    its estimate and announced counts are unchanged, and what it did not take is counted."""
    with Store(":memory:") as store:
        col = Collector(SCENARIO, store, _Address(), {"alpha": 3}, op=OP, started_s=0.0, keys={"alpha": KEY})
        before = sum(col.counts.values())
        col._on_message(f"aoa/v2/{OP}/alpha/{vehicle}/{kind}", payload, qos)
        assert col.announced_seq == {} and col.reports == []
        assert sum(col.counts.values()) == before + 1


@settings(max_examples=150, deadline=None)
@given(payload=st.one_of(st.binary(max_size=300), JSON.map(lambda v: json.dumps(v).encode())))
def test_any_resend_request_is_served_or_counted(payload: bytes) -> None:
    """Any bytes and any JSON on a vehicle's resend topic: the agent never raises, serves nothing unsigned."""
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        a: Any = _agent(Path(d))
        a.cfg = replace(a.cfg, key=KEY)
        a.outbox.add(_m(1))
        a._resend(payload)
        assert a.reporter.pending == 0 and a.state.refused_requests == 1
        a.outbox.close()


class _Address:
    """The broker address a collector is built with when no message goes through a broker."""

    url = "mqtt://127.0.0.1:9"


async def test_junk_on_every_topic_of_a_live_operation_stops_nothing() -> None:
    """Through a broker: junk, retained and not, at QoS 0 and 1, on every topic of the operation's tree
    (reports, statuses, the ground's claim, resend requests, estimates). The ground keeps running and
    counts each message it reads; a genuine status sent afterwards (the positive event) is taken."""
    sc = load_scenario(ROOT / "missions" / "single-trf.toml")
    async with EmbeddedBroker() as broker:
        with Store(":memory:") as store:
            col = Collector(
                sc, store, broker.address, {"alpha": 3}, op=OP, started_s=0.0, keys={"alpha": KEY}
            )
            task = asyncio.create_task(col.run())
            try:
                await asyncio.wait_for(col.connected.wait(), 10)
                junk = [
                    b"",
                    b"\x00\xff",
                    b"[]",
                    b'{"state": null}',
                    b'{"first": 1e999, "last": 1}',
                    b"{" * 500,
                ]
                topics = [
                    f"aoa/v2/{OP}/alpha/{v}/{k}"
                    for v in ("cr", "er1", "er2")
                    for k in ("toa", "status", "resend", "estimate")
                ]
                topics += [ground_status_topic(OP) + "x", f"aoa/v2/{OP}/alpha/estimate"]
                async with broker.address.client("attacker", clean_session=True) as c:
                    for t in topics:
                        for i, j in enumerate(junk):
                            await c.publish(t, j, qos=i % 2, retain=i % 3 == 0)
                topic = status_topic(OP, "alpha", "er1")
                async with broker.address.client("er1", clean_session=True) as c:
                    await c.publish(topic, status_payload("online", 4, key=KEY, topic=topic), qos=1)
                await _until(lambda: col.announced_seq.get(("alpha", "er1")) == 4)
                assert not task.done() and col.reports == []
                rejected = sum(v for k, v in col.counts.items() if k.startswith(("rejected", "ignored")))
                assert rejected >= 6 * 6  # every junk message on a report or status topic, counted
            finally:
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)


def _pps_run(fit_edges: int, seed: int) -> np.ndarray:
    """Arrival mapping errors (s) for a receiver whose crystal is 20 ppm fast and drifting 0.0002 ppm/s (0.012 ppm a minute, a TCXO warming),
    its PPS edges jittering by 10 ns (σ) and quantised by the GNSS receiver's 48 MHz clock (qErr in
    ±10.4 ns, reported on the SYNC line), arrivals uniformly between edges."""
    rng = np.random.default_rng(seed)
    clock = TickClock()
    clock.FIT_EDGES = fit_edges  # type: ignore[misc]
    rx = SerialReceiver(base_unix_s=1_800_000_000.0, clock=clock)
    nominal = 1e12 / DW1000_TICK_PS

    def ticks_at(t: float) -> int:  # the receiver's counter at GNSS time 1_800_000_000 + t
        return round(nominal * (t + 20e-6 * t + 0.5 * 0.0002e-6 * t * t)) % WRAP

    errors = []
    for s in range(1, 120):
        qerr = rng.uniform(-10.4e-9, 10.4e-9)
        edge = s + qerr + rng.normal(0.0, 10e-9)  # the edge comes qErr late, plus the jitter
        rx.feed(f"SYNC {ticks_at(edge)} {1_800_000_000 + s} {round(qerr * 1e12)}")
        t = s + rng.uniform(0.0, 1.0)
        a = rx.feed(f"RX {s} {ticks_at(t)}")
        if s > 10 and a is not None:
            errors.append((a.toa_ps - T0_PS) * 1e-12 - t)  # exact ps: a float Unix time has 0.24 µs steps
    assert rx.bad_syncs == 0
    return np.array(errors)


def test_the_pps_filter_maps_arrivals_closer_than_two_edges_did() -> None:
    """Issue 20 §5: mapping each arrival through the last two PPS edges put it 15.1 ns (RMS, 4.5 m of
    range) from the truth with a 10 ns PPS jitter; the fit over eight edges with qErr corrected puts it
    within 6.4 ns (1.9 m), measured against the simulated truth over 109 arrivals (seed 5)."""
    two = _pps_run(2, seed=5)
    eight = _pps_run(8, seed=5)
    rms_two, rms_eight = float(np.sqrt(np.mean(two**2))), float(np.sqrt(np.mean(eight**2)))
    print(f"PPS mapping RMS: two edges {rms_two * 1e9:.1f} ns, eight {rms_eight * 1e9:.1f} ns")
    assert rms_eight < 0.6 * rms_two and rms_eight < 8e-9, (rms_two, rms_eight)


def _stop_mapping_errors(truth: PpsTruth, stops: int, pulses: int, seed: int) -> np.ndarray:
    """(stops, pulses) mapping errors (s) of arrivals through the onboard filter: stops of ``pulses``
    arrivals 1 s apart, 15 s apart (their fits share no edge), each at a random phase against the PPS."""
    rng = np.random.default_rng(seed)
    starts = 12.0 + 15.0 * np.arange(stops) + rng.random(stops)
    arrivals = (starts[:, None] + np.arange(pulses)[None, :]).ravel()
    rx = SerialReceiver(base_unix_s=float(truth.base_unix_s))
    errors = []
    for line, t in serial_lines(truth, arrivals, seed + 1):
        a = rx.feed(line)
        if t is not None:
            assert a is not None
            errors.append((a.toa_ps - T0_PS) * 1e-12 - t)
    assert rx.bad_syncs == 0
    return np.array(errors).reshape(stops, pulses)


@pytest.mark.parametrize("jitter_ns", [2.0, 10.0])
def test_the_time_transfer_error_through_the_onboard_filter_is_the_noise_models(jitter_ns: float) -> None:
    """Issue 20 §5: the simulated serial receiver (PPS jitter, qErr reported and a 20 ppm crystal, no
    drift) through ``SerialReceiver``'s fit, against ``science.timing``: the variance of a 5-pulse stop's
    mean mapping error (600 stops) inside the χ²(599) band at 0.1 % of σ_e²·v(5, 1 s), where v counts
    the errors' correlation over the stop (independent arrivals would have a third of it); one arrival's
    RMS within 10 % of σ_e √(Σw²)."""
    n, p = 600, 5
    e = _stop_mapping_errors(PpsTruth(jitter_ns=jitter_ns, drift_ppm_s=0.0), n, p, seed=int(jitter_ns))
    model = (jitter_ns * 1e-9) ** 2 * timing_factor(p, 1.0)
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], n - 1) / (n - 1)
    ratio = float(np.mean(e.mean(axis=1) ** 2)) / model  # the truth's mean error is 0
    assert lo <= ratio <= hi, (ratio, lo, hi)
    one = float(np.mean([np.sum(arrival_weights(np.array([ph]))[1] ** 2) for ph in np.arange(16) / 16]))
    rms = float(np.sqrt(np.mean(e**2)))
    assert rms == pytest.approx(jitter_ns * 1e-9 * np.sqrt(one), rel=0.1)
    assert timing_factor(p, 1.0) > 2.0 * one / p


def test_a_drifting_crystal_adds_a_bias_the_fit_cannot_follow() -> None:
    """A TCXO warming by 0.2 ppb a second: the eight-edge line lags the curving clock by about 1 ns (a
    third of a metre; ``docs/onboard.md`` says to let the receiver warm up), while the stops' scatter
    stays the model's within 15 %."""
    truth = PpsTruth(jitter_ns=5.0, drift_ppm_s=0.0002)
    e = _stop_mapping_errors(truth, 300, 5, seed=9)
    bias = float(e.mean())
    assert 0.3e-9 < bias < 2e-9, bias
    sd = float(np.std(e.mean(axis=1)))
    assert sd == pytest.approx(5e-9 * np.sqrt(timing_factor(5, 1.0)), rel=0.15)


def test_an_odd_pps_edge_is_gated_and_a_stopped_pps_stops_measuring() -> None:
    """An edge 1 µs off the fit is refused and counted; three in a row mean the receiver's clock jumped
    and the fit restarts; an arrival more than 3 s past the last edge is counted stale, not measured."""
    rx = SerialReceiver(base_unix_s=1_800_000_000.0)
    for s in range(4):
        rx.feed(f"SYNC {1_000_000 + s * PPS_TICKS} {1_800_000_001 + s}")
    rx.feed(f"SYNC {1_000_000 + 4 * PPS_TICKS + round(1e6 / DW1000_TICK_PS)} {1_800_000_005}")
    assert rx.bad_syncs == 1
    assert rx.feed(f"RX 1 {1_000_000 + 4 * PPS_TICKS}") is not None
    assert rx.feed(f"RX 2 {1_000_000 + 7 * PPS_TICKS}") is None and rx.stale == 1
    jump = 5 * PPS_TICKS
    for s in range(5, 8):  # the clock jumped by 5 s of ticks: refused twice, then taken
        rx.feed(f"SYNC {1_000_000 + (s + 5) * PPS_TICKS} {1_800_000_001 + s}")
    assert rx.bad_syncs == 3
    a = rx.feed(f"RX 3 {1_000_000 + jump + 7 * PPS_TICKS + PPS_TICKS // 2}")
    assert a is not None and abs(a.unix_s - (1_800_000_008.5)) < 1e-6
    assert rx.feed("SYNC 1 2 3000000") is None and rx.ignored >= 1  # a qErr of 3 µs is not one


# --- the operation's time: GNSS, not the laptop (§5) ----------------------------------------------


def test_gnss_time_corrects_a_clock_over_a_second_off_and_says_it_once() -> None:
    """The median of the vehicles' offsets corrects the ground's clock only beyond a second (the link's
    latency stays below it); a receiver without a fix (time before 2020) is refused and counted."""
    from aoa_rescue.gnsstime import GnssTime

    g = GnssTime()
    assert g.offset_s() is None and g.correction_s() == 0.0
    assert g.take(1, 1_000.0, 1_000.0) is None and g.refused == 1  # 1970: no fix yet
    assert g.take(1, 1_800_000_000.4, 1_800_000_000.0) is None and g.correction_s() == 0.0
    said = g.take(2, 1_800_000_300.0, 1_800_000_000.0)
    assert g.correction_s() == pytest.approx(150.2)  # the median of two
    assert said is not None and "150.2 s behind the vehicles' GNSS time" in said
    assert g.take(3, 1_800_000_300.0, 1_800_000_000.0) is None  # said once
    assert g.correction_s() == pytest.approx(300.0)


async def test_a_laptop_clock_minutes_off_rejects_no_report(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """§5: the laptop is 5 min behind the vehicles' GNSS time (no NTP in the field). The operation's start
    (the agents' ToA base) comes from the vehicles' SYSTEM_TIME, the offset is said once, and a report
    stamped in GNSS time now is accepted (it was rejected as outside_operation_time)."""
    import time

    from aoa_rescue.ground.service import Ground, prepare_operation
    from aoa_rescue.report import Measurement, ToaReport, toa_topic
    from aoa_rescue.simulation.autopilot.fake import FakeVehicle, FakeVehicleConfig

    from .test_run import with_free_ports

    off_s = 300.0
    monkeypatch.setenv("AOA_REPORT_KEY_ALPHA", KEY.hex())
    sc = load_scenario(with_free_ports("single-drf", tmp_path))
    missions = prepare_operation(sc, tmp_path / "o")
    loop = asyncio.get_running_loop()
    links = {(t.name, v.name): v.link for t, v in sc.all_vehicles()}
    configs = [
        FakeVehicleConfig(
            sysid=m.sysid,
            link=links[(m.team, m.vehicle)].replace("udpout", "udpin"),
            home_lat_deg=m.home_lat_e7 / 1e7,
            home_lon_deg=m.home_lon_e7 / 1e7,
            utc_epoch_s=time.time() + off_s,
            epoch_s=loop.time(),
        )
        for _, m in missions.missions()
    ]
    async with EmbeddedBroker() as broker, contextlib.AsyncExitStack() as fakes:
        for cfg in configs:
            await fakes.enter_async_context(FakeVehicle(cfg))
        async with Ground(missions, tmp_path / "o", broker=broker.address.url) as g:
            col = g.collector
            assert col is not None
            gnss_now = time.time() + off_s
            assert abs(col.started_s - gnss_now) < 5.0, col.started_s - gnss_now
            said = [e.text for e in g.events if "GNSS time" in e.text]
            assert len(said) == 1 and "s behind the vehicles' GNSS time" in said[0], said
            assert abs(g.clock() - gnss_now) < 2.0
            stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(gnss_now + 10)) + ".000000Z"
            m = Measurement("alpha", "cr", "center", 0, 3, 10**13, 46.519, 6.567, 20.0, stamp)
            r = ToaReport.of(m, col.op, 1).signed(KEY)
            assert col.handle(toa_topic(col.op, "alpha", "cr"), r.to_json()) is Outcome.ACCEPTED, col.counts


# --- the disk ------------------------------------------------------------------------------------


def test_an_empty_store_is_deleted_and_no_archive_is_overwritten(tmp_path: Path) -> None:
    """§9: a run killed at its start left an empty ``operation-<time>.db`` beside the store; now a store
    that holds nothing is deleted, and two stores archived within one second keep both."""
    from aoa_rescue.ground.opening import archive_previous

    sc = load_scenario(ROOT / "missions" / "single-trf.toml")
    db = tmp_path / "operation.db"
    with Store(db) as s:
        s.set_meta("operation_id", OP)
    assert archive_previous(db, sc, fresh=True) is None
    assert list(tmp_path.iterdir()) == []
    kept = []
    for i in range(2):
        with Store(db) as s:
            s.add_rejection("t", "malformed", f"run {i}", b"x")
        os.utime(db, (1_800_000_000, 1_800_000_000))  # both ended in the same second
        said = archive_previous(db, sc, fresh=True)
        assert said is not None and said.startswith("previous operation kept as operation-")
        kept.append(said.rsplit(" ", 1)[1])
    assert len(set(kept)) == 2 and not db.exists()
    for name, i in zip(kept, range(2), strict=True):
        with Store(tmp_path / name) as s:
            assert s.rejection_counts() == {"malformed": 1}
            assert s.db.execute("SELECT detail FROM rejections").fetchone()[0] == f"run {i}"


@pytest.fixture
def full_disk(tmp_path: Path) -> Any:
    """A 200 KiB tmpfs: room for the mission files, not for the operation's store (root only)."""
    import subprocess

    mnt = tmp_path / "tiny"
    mnt.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(mnt)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({done.stderr.decode().strip()[:80]})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.slow  # the default tier keeps within its 5 minutes
def test_a_full_disk_is_one_line_naming_the_file(full_disk: Path, tmp_path: Path) -> None:
    """§9: a full disk at store creation was a traceback; now ``run`` says which file cannot be written
    and exits 2 (the mission files fit, the store does not)."""
    import subprocess
    import sys

    from .test_run import with_free_ports

    scenario = with_free_ports("single-drf", tmp_path)
    out = full_disk / "o"
    done = subprocess.run(
        [sys.executable, "-m", "aoa_rescue.cli", "run", str(scenario), "--simulate", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert "cannot be written (database or disk is full)" in last or "cannot write" in last, last
    assert str(out) in last


def test_an_agent_whose_disk_is_full_says_so_and_measures_again_when_it_can(full_disk: Path) -> None:
    """The outbox on a full disk raised out of the link handler at every arrival (a traceback each); now
    the arrival is counted as not kept, nothing unkept is sent, the agent's status says why it cannot
    measure (the ground then refuses to arm it), and it measures again once there is room."""
    from aoa_rescue.onboard.stops import MissionCopy
    from aoa_rescue.plan.missions.items import Frame, MavCmd, MissionItem, e7

    a: Any = _agent(full_disk, "replay:x")
    lat0, lon0 = 46.5190, 6.5670
    wp = MissionItem(
        MavCmd.NAV_WAYPOINT, Frame.GLOBAL_RELATIVE_ALT, 5.0, lat_e7=e7(lat0), lon_e7=e7(lon0), alt_m=30.0
    )
    a.autopilot.mission = MissionCopy({3: 0}, [wp, wp, wp, wp])
    a.autopilot.mission_total, a.autopilot.current_seq = 3, 3  # as ArduPilot counts it: without home
    a.time.update(int(a.base_s * 1e6), 10_000)
    for k in range(30):
        a.track.add(Sample(10_000 + k * 200, lat0, lon0, 30.0))
    filler = full_disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
    with contextlib.suppress(OSError):
        while True:
            os.write(fd, b"\0" * 4096)
    os.close(fd)
    for p in range(1, 6):
        a.hear(Arrival(p, a.base_s + p, 10**12 + p * 10**12))
    assert a.state.unkept == 5 and a.state.measured == 0 and a.reporter.pending == 0
    assert a.state.health["outbox"].startswith("cannot be written")
    assert (a.not_ready() or "").startswith("outbox: cannot be written")
    filler.unlink()
    a.hear(Arrival(6, a.base_s + 5.5, 7 * 10**12))
    assert a.state.measured == 1 and a.state.health["outbox"] == "ok" and a.not_ready() is None
    assert [r.pulse for r in a.outbox.range(1, 10)] == [6]
    a.outbox.close()


# --- every topic, through a broker, to a running ground and a running agent (§2) -----------------

TREE = (
    "alpha/cr/toa",
    "alpha/er1/toa",
    "alpha/er2/toa",
    "alpha/cr/status",
    "alpha/er1/status",
    "alpha/er2/status",
    "alpha/er1/resend",
    "alpha/er2/resend",
    "alpha/estimate",
    "ground/status",
)
REPORT_TIME_S = 1_797_444_000.0  # 2026-12-16T18:00:00Z, the time of ``_m``'s measurements


@contextlib.asynccontextmanager
async def _field_broker(workdir: Path) -> AsyncIterator[Any]:
    """mosquitto, the field's broker, where it is installed (CI installs it); else the embedded one. The
    embedded amqtt broker itself fails on some junk (seen: ``dictionary changed size during iteration``
    in its connection handler), which is not what this test is about."""
    if MOSQUITTO is None:
        async with EmbeddedBroker() as broker:
            yield broker
        return
    broker = Mosquitto(workdir)
    broker.start()
    try:
        yield broker
    finally:
        broker.stop()


@settings(max_examples=3, deadline=None, derandomize=True)  # seeded: the same three examples every run
@given(
    messages=st.lists(
        st.tuples(
            st.sampled_from(TREE),
            st.one_of(st.binary(max_size=200), JSON.map(lambda v: json.dumps(v).encode())),
            st.sampled_from([0, 1]),
            st.booleans(),
        ),
        min_size=5,
        max_size=30,
    )
)
def test_any_messages_on_the_operation_tree_stop_neither_the_ground_nor_an_agent(
    messages: list[tuple[str, bytes, int, bool]],
) -> None:
    """Any bytes and any JSON, retained or not, at QoS 0 or 1, on every topic of an operation's tree,
    through a real broker to a running collector and a running onboard agent (er1): both keep running,
    nothing is stored or announced from the junk, and afterwards a genuine signed resend request is
    still served end to end (the positive event: the report reaches the ground's store)."""
    import tempfile

    from aoa_rescue.onboard.agent import Agent, AgentConfig

    async def scenario(data: Path) -> None:
        async with _field_broker(data) as broker:
            with Store(":memory:") as store:
                col = Collector(
                    SCENARIO, store, broker.address, {"alpha": 3}, op=OP, started_s=REPORT_TIME_S - 60,
                    keys={"alpha": KEY}, clock=lambda: REPORT_TIME_S + 60,
                )  # fmt: skip
                team = SCENARIO.teams[0]
                er1 = next(v for v in team.vehicles if v.name == "er1")
                port = _free_udp_port()
                agent = Agent(
                    AgentConfig(
                        SCENARIO, team, er1, f"udpout:127.0.0.1:{port}", broker.address, data, KEY, op=OP
                    )
                )
                tasks = [asyncio.create_task(col.run()), asyncio.create_task(agent.run())]
                try:
                    await asyncio.wait_for(col.connected.wait(), 10)
                    await _until(lambda: col.vehicle_status.get(("alpha", "er1")) == "online")
                    assert agent.outbox is not None
                    kept = agent.outbox.add(_m(1))  # in the outbox, never sent: only a resend brings it
                    await asyncio.sleep(0.3)  # the agent's resend subscription is up (its own client)
                    async with broker.address.client("attacker", clean_session=True) as c:
                        for topic, payload, qos, retain in messages:
                            await c.publish(f"aoa/v2/{OP}/{topic}", payload, qos=qos, retain=retain)
                    resend = resend_topic(OP, "alpha", "er1")
                    request: dict[str, object] = {"first": 1, "last": 1, "id": "x", "t": REPORT_TIME_S}
                    request["sig"] = control_sig(KEY, resend, request)
                    async with broker.address.client("ground-2", clean_session=True) as c:
                        await c.publish(resend, json.dumps(request).encode(), qos=1)
                    await _until(lambda: len(col.reports) == 1, 15.0)
                    assert not any(t.done() for t in tasks), [t.exception() for t in tasks if t.done()]
                    assert col.reports[0].seq == kept.seq and col.reports[0].pulse == 1
                    assert set(col.announced_seq) <= {("alpha", "er1")}
                    assert col.announced_seq.get(("alpha", "er1"), 0) <= 1
                    junk_resends = sum(1 for t, *_ in messages if t == "alpha/er1/resend")
                    assert agent.state.refused_requests <= junk_resends
                finally:
                    await cancel_and_wait(tasks)

    with tempfile.TemporaryDirectory() as d:
        asyncio.run(scenario(Path(d)))


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# --- supervised tasks (§4) ----------------------------------------------------------------------


async def test_a_failing_one_shot_action_is_an_error_in_the_event_log() -> None:
    """An in-flight action (a stop heard, a termination, a CR's release) that raised ended silently; now
    it is an error in the event log, and the finished task is not kept."""
    from types import SimpleNamespace

    from aoa_rescue.ground.inflight import InFlight

    said: list[tuple[str, str]] = []
    f: Any = InFlight.__new__(InFlight)
    f.state = SimpleNamespace(events=SimpleNamespace(log=lambda lv, tx: said.append((lv, tx))))
    f._side = []

    async def boom() -> None:
        raise RuntimeError("a bug in an action")

    f._later(boom(), "release alpha/cr")
    await _until(lambda: bool(said))
    assert said == [("error", "release alpha/cr failed: RuntimeError: a bug in an action")]
    assert f._side == []


async def test_the_tak_feed_failing_is_said_not_lost(monkeypatch: pytest.MonkeyPatch) -> None:
    """The TAK feed's task had no watcher: an unexpected exception ended it in silence and the coordinator's
    map froze. Now the failure is an error in the event log."""
    from aoa_rescue.ground.tak import TakFeed
    from aoa_rescue.plan.scenario import TakConfig

    async def broken(_self: Any) -> Any:
        raise RuntimeError("pytak changed its API")

    monkeypatch.setattr(TakFeed, "_connect", broken)
    logs: list[tuple[str, str]] = []
    cfg = TakConfig(url="tcp://127.0.0.1:9", stale_s=30, period_s=0.5)
    async with TakFeed(cfg, SCENARIO.teams, OP, lambda: None, lambda lv, t: logs.append((lv, t))):
        await _until(lambda: any(lv == "error" for lv, _ in logs))
    assert ("error", "TAK feed failed: RuntimeError: pytak changed its API: no more CoT is sent") in logs


def test_collect_keeps_the_agents_gnss_time_from_their_live_statuses() -> None:
    """§5 for ``collect`` (no MAVLink to learn GNSS time from): the laptop is 5 min behind; a live signed
    status carries the agent's GNSS time, the collector's clock follows it, and a report stamped in GNSS
    time is accepted. A retained status (it may be hours old) or an unsigned one moves nothing."""
    import time

    from aoa_rescue.report import Measurement, ToaReport, toa_topic

    off_s = 300.0
    gnss_now = time.time() + off_s
    said: list[str] = []
    with Store(":memory:") as store:
        col = Collector(
            SCENARIO, store, _Address(), {"alpha": 3}, op=OP, started_s=gnss_now - 60, keys={"alpha": KEY},
            on_event=lambda _lv, tx: said.append(tx),
        )  # fmt: skip
        stamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(gnss_now + 10)) + ".000000Z"
        m = Measurement("alpha", "cr", "center", 0, 3, 10**13, 46.519, 6.567, 20.0, stamp)
        r = ToaReport.of(m, OP, 1).signed(KEY)
        topic = status_topic(OP, "alpha", "cr")
        with store.transaction():
            assert col.handle(toa_topic(OP, "alpha", "cr"), r.to_json()) is Outcome.REJECTED  # 5 min ahead
        unsigned = json.dumps({"state": "online", "t": gnss_now}).encode()
        col.handle_batch([(topic, unsigned, 1)])
        col.handle_batch(
            [(topic, status_payload("online", 0, key=KEY, topic=topic, time_s=gnss_now), 1)], [True]
        )
        assert col.statuses.gnss.offset_s() is None and abs(col.now_s() - time.time()) < 1.0
        col.handle_batch([(topic, status_payload("online", 0, key=KEY, topic=topic, time_s=gnss_now), 1)])
        assert abs(col.now_s() - gnss_now) < 1.0
        clock = [t for t in said if "GNSS time" in t]
        assert len(clock) == 1 and "300.0 s behind the vehicles' GNSS time" in clock[0], said
        r2 = ToaReport.of(replace(m, pulse=4), OP, 2).signed(KEY)
        with store.transaction():
            assert col.handle(toa_topic(OP, "alpha", "cr"), r2.to_json()) is Outcome.ACCEPTED, col.counts


# --- alarms that mean something (issue 21 §5) -----------------------------------------------------


def test_an_alarm_that_turns_out_wrong_is_withdrawn_in_the_same_log() -> None:
    """Withdrawing marks the alarm (the front ends grey it out, run's summary leaves it out) and says
    why, once; an unknown key says nothing."""
    from aoa_rescue.ground.events import EventLog

    log = EventLog()
    log.log("error", "alpha/er1: no reports for stop 2", key="reports:er1:1")
    assert log.standing("reports:er1:1")
    log.withdraw("reports:er1:1", "12 reports of it arrived late")
    log.withdraw("reports:er1:1", "again")  # nothing standing: nothing said
    log.withdraw("nothing", "x")
    assert [(e.level, e.text, e.withdrawn) for e in log.events] == [
        ("error", "alpha/er1: no reports for stop 2", True),
        ("info", "withdrawn: alpha/er1: no reports for stop 2: 12 reports of it arrived late", False),
    ]


def test_a_link_is_lost_after_its_own_usual_gaps_and_not_right_after_the_ground_stalled(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Under load every demo printed nine ``no heartbeat for 1.6 s`` at a time: the ground's own loop had
    stood still. Silence right after a stall of the ground's check is not a lost link; a jittery link
    (gaps up to 2 s) is judged against its own gaps; a real loss is an error, withdrawn when it is back."""
    from types import SimpleNamespace

    from aoa_rescue.ground import vehicles as vmod
    from aoa_rescue.ground.events import EventLog
    from aoa_rescue.ground.vehicles import Telemetry, VehicleState
    from aoa_rescue.plan.missions.builder import build_scenario_missions
    from aoa_rescue.plan.planning import plan_scenario

    now = [1000.0]
    monkeypatch.setattr(vmod.time, "monotonic", lambda: now[0])
    mission = build_scenario_missions(plan_scenario(SCENARIO))[0].missions[1]
    v = VehicleState(mission)
    log = EventLog()
    t = Telemetry({v.label: v}, log, listen_only=True, on_reached=lambda *_: None, on_mission=lambda _v: None)
    beat = SimpleNamespace(custom_mode=0, base_mode=0)

    def tick(dt: float, heartbeat: bool) -> None:
        now[0] += dt
        if heartbeat:
            t._heartbeat(v, beat)  # type: ignore[arg-type]
        t.check()

    for _ in range(10):  # a jittery link: heartbeats 2 s apart at worst
        tick(0.5, False), tick(0.5, False), tick(0.5, False), tick(0.5, True)
    assert v.lost_after_s() == pytest.approx(3.0) and not v.lost
    tick(3.5, False)  # the ground's check comes 3.5 s late: it was starved, and heard nothing meanwhile
    assert not v.lost  # 3.5 s of silence, past this link's 3.0 s, but the ground could not have heard
    for _ in range(8):  # then a real silence: 4 s more
        tick(0.5, False)
    assert v.lost and [e.level for e in log.events] == ["error"]
    assert "no heartbeat for" in log.events[0].text and "check its radio" in log.events[0].text
    tick(0.5, True)
    assert not v.lost and log.events[0].withdrawn
    assert log.events[1].text.startswith("withdrawn: ") and "heard again after" in log.events[1].text


async def test_a_stop_without_reports_is_an_error_only_on_evidence_and_withdrawn_if_they_come(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Under load every demo printed red ``no reports for stop 3`` for explorers whose reports came a few
    seconds late. Now: reports that are merely late (the CR's are late too) raise nothing; a stop whose
    CR has gone on a whole hover past the stop's end is an error at once (past the explorer's newest
    report is not enough: that is its previous stop's end); if its reports come after all, the error is
    withdrawn."""
    from types import SimpleNamespace

    from aoa_rescue.ground import inflight as fmod
    from aoa_rescue.ground.events import EventLog
    from aoa_rescue.ground.inflight import InFlight

    monkeypatch.setattr(fmod, "STOP_REPORT_GRACE_S", 0.0)
    team = SCENARIO.teams[0]
    period = SCENARIO.simulation.pulse_period_s
    hover = int(team.hover_s / period)
    reports: list[Any] = []
    log = EventLog()
    connected = asyncio.Event()
    connected.set()
    col = SimpleNamespace(
        reports=reports, connected=connected, statuses=SimpleNamespace(measuring=lambda _key: "ok")
    )
    state = SimpleNamespace(
        collector=col,
        events=log,
        scenario=SCENARIO,
        team=lambda _t: team,
        cr_name=lambda _t: "cr",
        unmeasured=frozenset(),
    )
    f: Any = InFlight.__new__(InFlight)
    f.state = state
    er: Any = SimpleNamespace(
        label="alpha/er1 (sysid 2)", mission=SimpleNamespace(team="alpha", vehicle="er1")
    )

    def add(vehicle: str, stop: int, pulses: range) -> None:
        reports.extend(SimpleNamespace(team="alpha", vehicle=vehicle, stop=stop, pulse=p) for p in pulses)

    def heard(k: int) -> asyncio.Task[None]:  # the stop has just ended: the CR's newest pulse is its end
        cr_then = max(r.pulse for r in reports if r.vehicle == "cr")
        return asyncio.create_task(f._heard_stop(er, k, cr_then))

    # late, not missing: neither the CR's nor the explorer's reports are in yet; they come after 1 s
    add("er1", 0, range(0, hover))
    add("cr", 0, range(0, hover))
    task = heard(1)
    await asyncio.sleep(1.0)
    add("er1", 1, range(2 * hover, 3 * hover))
    add("cr", 0, range(2 * hover, 4 * hover + 1))
    await asyncio.wait_for(task, 5)
    assert list(log.events) == []
    # not yet: the CR's reports have gone past the explorer's newest (its previous stop's end), but not
    # a hover past what the CR had when the stop ended: on a starved machine one
    # vehicle's reports come seconds behind another's, and an alarm now would be false
    add("cr", 0, range(4 * hover, 6 * hover))
    task = heard(2)
    await asyncio.sleep(1.2)
    assert list(log.events) == []
    # missing: the CR has gone on a hover past the stop's end, the explorer has not
    add("cr", 0, range(6 * hover, 7 * hover + 1))
    await _until(lambda: any(e.level == "error" for e in log.events), 3)
    (alarm,) = log.events
    assert alarm.text.startswith("alpha/er1 (sysid 2): no reports for stop 3 (the whole hover;")
    add("er1", 2, range(4 * hover, 5 * hover))  # … they were on their way after all
    await asyncio.wait_for(task, 5)
    assert log.events[0].withdrawn
    assert log.events[1].text.endswith(f"{hover} reports of it arrived late")
    # short: an agent restart cut the hover; few of its pulses came, the CR has gone on a hover past it
    few = int(fmod.SHORT_STOP_FRACTION * hover)
    assert hover >= 4 and few >= 1
    add("er1", 3, range(7 * hover, 7 * hover + few))
    add("cr", 0, range(7 * hover + 1, 9 * hover + 1))
    task = heard(3)
    await asyncio.sleep(1.2)
    assert len(log.events) == 2  # the CR has not gone a hover past the stop's end yet
    add("cr", 0, range(9 * hover + 1, 10 * hover + 2))
    await _until(lambda: len(log.events) == 3, 3)
    assert log.events[2].level == "warning" and log.events[2].text.startswith(
        f"alpha/er1 (sysid 2): stop 4 is short: {few} reports of the {hover} pulses its hover should hear"
    )
    add("er1", 3, range(7 * hover + few, 8 * hover))  # the rest, late after all: withdrawn
    await asyncio.wait_for(task, 5)
    assert log.events[2].withdrawn and log.events[3].text.startswith("withdrawn: ")


def test_silence_the_ground_could_not_hear_is_not_a_lost_link() -> None:
    """A saturated process (a fifth of a core for nine simulated vehicles, or a laptop under load) runs
    every callback late: a heartbeat 6 s apart then says nothing of the link. The loop's own lateness,
    summed by a probe, is taken off the silence; the same silence with no lateness is a lost link."""
    from aoa_rescue.aio import LoopLag

    lag = LoopLag(keep_s=10.0)
    for i in range(1, 61):  # 6 s of probes, each woke 90 ms late: 5.4 s the process was not listening
        lag.record(100.0 + 0.1 * i, 0.09)
    assert lag.lag_since(100.0) == pytest.approx(5.4)
    assert lag.lag_since(103.0) == pytest.approx(0.09 * 30, rel=0.05)
    assert lag.lag_since(200.0) == 0.0
    for i in range(61, 200):  # later probes on time; the oldest drop out of what is kept
        lag.record(100.0 + 0.1 * i, 0.0)
    assert lag.lag_since(50.0) == 0.0  # what is no longer kept (over 10 s old) excuses no silence


def test_arducopters_restart_after_our_upload_is_a_note_and_its_refusals_stay_warnings() -> None:
    """ArduCopter answers every upload in AUTO (each re-plan) with a severity-2 ``Auto mission changed,
    restarted command`` per item: the ground's own doing, a note, not a warning in every adaptive run;
    other severity ≤ 4 texts (a failsafe, a refusal) stay warnings."""
    from types import SimpleNamespace

    from aoa_rescue.ground.events import EventLog
    from aoa_rescue.ground.vehicles import Telemetry, VehicleState
    from aoa_rescue.plan.missions.builder import build_scenario_missions
    from aoa_rescue.plan.planning import plan_scenario

    v = VehicleState(build_scenario_missions(plan_scenario(SCENARIO))[0].missions[1])
    log = EventLog()
    t = Telemetry({v.label: v}, log, listen_only=True, on_reached=lambda *_: None, on_mission=lambda _v: None)
    for text in ("Auto mission changed, restarted command", "Battery 1 low"):
        msg = SimpleNamespace(text=text, severity=2, get_srcComponent=lambda: 1)
        t._statustext(v, msg)  # type: ignore[arg-type]
    assert [(e.level, e.text.split(": ", 1)[1]) for e in log.events] == [
        ("info", "Auto mission changed, restarted command"),
        ("warning", "Battery 1 low"),
    ]


def test_a_firmware_the_storage_rules_were_not_read_from_is_a_warning_once() -> None:
    """AUTOPILOT_VERSION (the ground asks for it with the telemetry): a version the verify's rules were
    checked against says nothing; another one is a warning, once; 0 (not said) is not judged."""
    from types import SimpleNamespace

    from aoa_rescue.ground.events import EventLog
    from aoa_rescue.ground.vehicles import Telemetry, VehicleState
    from aoa_rescue.plan.missions.builder import build_scenario_missions
    from aoa_rescue.plan.planning import plan_scenario

    mission = build_scenario_missions(plan_scenario(SCENARIO))[0].missions[1]
    texts = []
    for version in (0x04070000, 0x04030700, 0):
        v, log = VehicleState(mission), EventLog()
        t = Telemetry(
            {v.label: v}, log, listen_only=True, on_reached=lambda *_: None, on_mission=lambda _v: None
        )
        t.by_sysid = {mission.sysid: v}
        msg = SimpleNamespace(
            flight_sw_version=version,
            get_type=lambda: "AUTOPILOT_VERSION",
            get_srcSystem=lambda: mission.sysid,
            get_srcComponent=lambda: 1,
        )
        t.handle(msg)  # type: ignore[arg-type]
        t.handle(msg)  # type: ignore[arg-type]
        texts.append([(e.level, e.text) for e in log.events])
    assert texts[0] == [] and texts[2] == []
    assert (
        len(texts[1]) == 1 and texts[1][0][0] == "warning" and "ardupilot 4.3: the verify's" in texts[1][0][1]
    )


def test_the_end_of_the_mission_is_said_once_when_every_vehicle_has_landed() -> None:
    from aoa_rescue.ground.events import EventLog
    from aoa_rescue.ground.vehicles import Telemetry, VehicleState
    from aoa_rescue.link.commands import MissionState
    from aoa_rescue.plan.missions.builder import build_scenario_missions
    from aoa_rescue.plan.planning import plan_scenario

    vs = [VehicleState(m) for m in build_scenario_missions(plan_scenario(SCENARIO))[0].missions]
    log = EventLog()
    t = Telemetry({v.label: v for v in vs}, log, listen_only=True, on_reached=lambda *_: None,
                  on_mission=lambda _v: None)  # fmt: skip
    for v in vs:
        t.check()
        assert not any("mission complete" in e.text for e in log.events)  # not before the last one
        v.armed, v.alt_m, v.mission_state = False, 0.1, int(MissionState.COMPLETE)
    t.check()
    t.check()
    said = [e.text for e in log.events if "mission complete" in e.text]
    assert said == [f"mission complete: all {len(vs)} vehicles landed and disarmed"]
