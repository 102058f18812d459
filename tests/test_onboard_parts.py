"""The onboard agent's parts without processes: interpolation against a known trajectory, the time base,
the durable outbox across a restart, and the serial receiver's tick wrap and clock ratio through a
pseudo-terminal with a fake receiver."""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import threading
import time
from dataclasses import replace
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from aoa_rescue.onboard.outbox import Outbox
from aoa_rescue.onboard.receivers import DW1000_TICK_PS, T0_PS, SerialReceiver, TickClock
from aoa_rescue.onboard.track import MAX_GAP_MS, PositionTrack, Sample, TimeBase
from aoa_rescue.report import Measurement

from .brokers import MOSQUITTO, Mosquitto


def test_interpolated_position_follows_a_known_trajectory() -> None:
    """A vehicle on a circle at 5 m/s sampled at 5 Hz: the interpolated position at instants between samples
    is within the chord error (< 2 cm), where the latest sample is up to a metre off."""
    r, v = 50.0, 5.0
    w = v / r
    lat0 = 46.5

    def truth(t: float) -> tuple[float, float]:
        north, east = r * np.sin(w * t), r * np.cos(w * t)
        return lat0 + north / 111_132.0, 6.5 + east / (111_320.0 * np.cos(np.radians(lat0)))

    track = PositionTrack()
    for k in range(100):
        t = k * 0.2
        la, lo = truth(t)
        track.add(Sample(round(t * 1000), la, lo, 30.0))
    rng = np.random.default_rng(1)
    worst_interp = worst_latest = 0.0
    for t in rng.uniform(0.5, 19.5, 500):
        got = track.at(t * 1000)
        assert got is not None
        la, lo = truth(t)
        err = np.hypot(
            (got.lat_deg - la) * 111_132.0, (got.lon_deg - lo) * 111_320.0 * np.cos(np.radians(lat0))
        )
        worst_interp = max(worst_interp, float(err))
        la_prev, lo_prev = truth(np.floor(t / 0.2) * 0.2)
        late = np.hypot((la_prev - la) * 111_132.0, (lo_prev - lo) * 111_320.0 * np.cos(np.radians(lat0)))
        worst_latest = max(worst_latest, float(late))
    assert worst_interp < 0.02 and worst_latest > 0.9
    assert track.at(-1.0) is None and track.at(19_900.0) is None  # not bracketed: no guess


def test_position_track_does_not_interpolate_across_a_gap_in_the_stream() -> None:
    """Samples lost for longer than MAX_GAP_MS (a stalled serial port, overflowed datagrams): an instant in
    the gap has no position (the agent counts the pulse as not covered), one either side still has."""
    track = PositionTrack()
    for ms in (0, 50, 100, 100 + MAX_GAP_MS + 1, 150 + MAX_GAP_MS + 1):
        track.add(Sample(ms, 46.519, 6.5668 + ms * 1e-8, 30.0, 0.0, 5.0, 0.0))
    assert track.at(75) is not None and track.at(125 + MAX_GAP_MS + 1) is not None
    assert track.at(101) is None and track.at(100 + MAX_GAP_MS) is None
    exact = PositionTrack()
    for ms in (0, MAX_GAP_MS):
        exact.add(Sample(ms, 46.519, 6.5668, 30.0))
    assert exact.at(MAX_GAP_MS / 2) is not None  # exactly MAX_GAP_MS apart: still interpolated


def test_time_base_pairs_boot_and_gnss_time() -> None:
    tb = TimeBase()
    assert not tb.valid
    tb.update(0, 1000)  # no GNSS time yet
    assert not tb.valid
    tb.update(1_700_000_000_000_000, 5000)
    assert tb.unix_s(6000) == pytest.approx(1_700_000_001.0)
    assert tb.boot_ms(1_700_000_002.0) == pytest.approx(7000.0)
    tb.update(1_700_000_100_000_000, 1000)  # the autopilot rebooted: a candidate, not yet a pairing
    assert not tb.valid and tb.resets == 0
    tb.update(1_700_000_101_000_000, 2000)
    tb.update(1_700_000_102_000_000, 3000)  # three that agree: a new pairing
    assert tb.valid and tb.resets == 1 and tb.unix_s(1000) == pytest.approx(1_700_000_100.0)
    assert tb.last_jump_s == pytest.approx(104.0)  # (1_700_000_100 − 1) − (1_700_000_000 − 5)


def test_time_base_over_recorded_arducopter_system_time_filters_jitter_and_says_a_jump() -> None:
    """Issue 22 §5: over the recorded ArduCopter SYSTEM_TIME (171 with GNSS time, offsets spread over
    1.0 ms) the filtered pairing stays within 0.5 ms of their mean; a lone outlier is dropped and counted;
    a GNSS time that jumps by 18 s (reacquired) is taken after three messages that agree, with nothing
    stamped meanwhile."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(Path(__file__).parent / "recordings" / "system-time.vehicle.tlog"))
    pairs = []
    while (m := log.recv_match(type="SYSTEM_TIME")) is not None:
        if m.time_unix_usec > 0:
            pairs.append((int(m.time_unix_usec), int(m.time_boot_ms)))
    assert len(pairs) == 171
    mean = float(np.mean([u / 1e6 - b / 1e3 for u, b in pairs]))
    tb, worst = TimeBase(), 0.0
    for k, (u, b) in enumerate(pairs):
        if k == 100:
            tb.update(u + 3_000_000, b)  # one wild message
            assert not tb.valid
        tb.update(u, b)
        if k >= 10:
            worst = max(worst, abs(tb.unix_s(b) - b / 1e3 - mean))
    assert worst < 0.5e-3 and tb.outliers == 1 and tb.resets == 0
    u, b = pairs[-1]
    for k in range(1, 4):  # GPS time reacquired 18 s later than the autopilot had extrapolated
        tb.update(u + k * 1_000_000 + 18_000_000, b + k * 1000)
        assert tb.valid == (k == 3)
    assert tb.resets == 1 and tb.last_jump_s == pytest.approx(18.0, abs=2e-3)


def _m(pulse: int) -> Measurement:
    return Measurement(
        "alpha", "er1", "explorer", 0, pulse, 10**12 + pulse, 46.5, 6.5, 30.0, "2026-12-16T18:00:00Z"
    )


def test_outbox_survives_a_restart(tmp_path: Path) -> None:
    """Numbering continues after the highest stored seq; what was never acknowledged comes back; any range
    can be read again; another operation's outbox is refused."""
    path = tmp_path / "o.db"
    key = b"k" * 32
    with Outbox(path, "20261216-180000-abcdef", "alpha", "er1", key) as ob:
        rs = [ob.add(_m(p)) for p in range(5)]
        for r in rs[:3]:
            ob.acked(r.seq)
    with Outbox(path, "20261216-180000-abcdef", "alpha", "er1", key) as ob:
        assert ob.last_seq == 5
        assert [r.seq for r in ob.unacked()] == [4, 5]
        assert ob.add(_m(9)).seq == 6
        assert [r.pulse for r in ob.range(2, 4)] == [1, 2, 3]
        ob.range(1, 1)[0].check_signature(key)
    with pytest.raises(ValueError, match="outbox of op"):
        Outbox(path, "20261216-190000-abcdef", "alpha", "er1", key)


def test_tick_clock_unwraps_and_measures_the_clock_ratio() -> None:
    """A 40-bit counter at 15.65 ps wraps every 17.2 s; a receiver clock 20 ppm fast: unwrapped ticks stay
    monotonic across three wraps, the ratio is measured from two PPS syncs, and an arrival mid-way maps to
    its GNSS time within a picosecond's rounding."""
    clock = TickClock()
    mod = 1 << 40
    rate = (1 + 20e-6) * 1e12 / DW1000_TICK_PS  # ticks per GNSS second
    start = mod - 1000
    raw = [(start + round(rate * s)) % mod for s in range(0, 60)]
    unwrapped = [clock.unwrap(x) for x in raw]
    assert all(b > a for a, b in itertools.pairwise(unwrapped))
    assert unwrapped[-1] - unwrapped[0] == round(rate * 59)
    clock.sync(unwrapped[10], 1_800_000_010)
    clock.sync(unwrapped[11], 1_800_000_011)
    assert clock.ready and clock.ratio == pytest.approx(1 + 20e-6, abs=1e-9)
    mid = unwrapped[10] + round(rate * 0.25)
    assert float(clock.unix_of(mid) - Fraction(1_800_000_010)) == pytest.approx(0.25, abs=1e-11)
    with pytest.raises(ValueError, match="outside the 40-bit counter"):
        clock.unwrap(mod)


def test_serial_receiver_through_a_pseudo_terminal() -> None:
    """A fake DW1000-class receiver writes SYNC and RX lines to a pseudo-terminal, its 40-bit counter
    wrapping mid-way; the agent's parser (reading the other end as a serial port) gives every pulse its
    GNSS time to the picosecond, and counts the lines it does not understand."""
    import serial

    master, slave = os.openpty()
    path = os.ttyname(slave)
    mod, rate = 1 << 40, (1 - 5e-6) * 1e12 / DW1000_TICK_PS
    base = 1_800_000_000
    t0 = mod - round(rate * 3.3)  # wraps 3.3 s in
    pulses = [(p, 0.1 + 0.5 * p + 1e-6 * p) for p in range(20)]  # (pulse, seconds after base)

    def receiver() -> None:
        lines = ["hello from the receiver"]
        for s in range(0, 12):
            lines.append(f"SYNC {(t0 + round(rate * s)) % mod} {base + s}")
            for p, t in pulses:
                if s <= t < s + 1:
                    lines.append(f"RX {p} {(t0 + round(rate * t)) % mod}")
        for line in lines:
            os.write(master, (line + "\n").encode())
            time.sleep(0.001)

    port = serial.Serial(path, 921600, timeout=0.2)  # opened first: opening flushes the input
    feeder = threading.Thread(target=receiver)
    feeder.start()
    parser = SerialReceiver(base_unix_s=base)
    got = []
    buf = b""
    deadline = time.monotonic() + 10
    while len(got) < len(pulses) - 2 and time.monotonic() < deadline:
        buf += port.read(4096)
        *lines, buf = buf.split(b"\n")
        for line in lines:
            a = parser.feed(line.decode())
            if a is not None:
                got.append(a)
    feeder.join(5)
    port.close()
    os.close(master)
    os.close(slave)
    assert parser.ignored == 1
    assert parser.unsynced == 2  # the RX lines before the second SYNC (no rate yet)
    by = {a.pulse: a for a in got}
    for p, t in pulses:
        if p in by:
            want = T0_PS + round(t * 1e12)
            assert abs(by[p].toa_ps - want) <= 20, (p, by[p].toa_ps - want)  # one 15.65 ps tick of rounding
    assert len(by) >= len(pulses) - 2


def test_the_agent_module_imports_without_io() -> None:
    """The parts are usable on their own (the agent is a thin loop around them)."""
    from aoa_rescue.onboard import agent

    assert agent.COMPID == 191 and asyncio.iscoroutinefunction(agent.Agent.run)


def test_simulated_receiver_noise_is_per_pulse_and_honest() -> None:
    """A pulse heard gets the same noise whatever was heard before it (so the speed-up, which changes
    which pulses a hover catches, does not reshuffle the noise of the others), and the noise has the
    team's σ: 4000 pulses, sample σ within its band at α = 0.001 (1 ± 3.29/√(2·3999) = ±3.7 %)."""
    from aoa_rescue.onboard.receivers import C_M_S, ReceiverNoise, SimulatedReceiver
    from aoa_rescue.plan.scenario import LatLon

    em = LatLon(46.52, 6.57)
    where = Sample(0, 46.5190, 6.5668, 30.0)

    def rx() -> SimulatedReceiver:
        return SimulatedReceiver(em, 1.0, 1_800_000_000.0, ReceiverNoise(0.38), (7, 2))

    a, b = rx(), rx()
    forward = {p: a.hear(p, where).toa_ps for p in range(4000)}
    backward = {p: b.hear(p, where).toa_ps for p in reversed(range(0, 4000, 3))}
    assert all(forward[p] == backward[p] for p in backward)
    base = np.array([T0_PS + round(p * 1e12) for p in range(4000)], dtype=np.float64)
    err_m = (np.array([forward[p] for p in range(4000)], dtype=np.float64) - base) * C_M_S * 1e-12
    err_m -= err_m.mean()  # the range itself
    ratio = float(err_m.std(ddof=1)) / 0.38
    assert 0.963 < ratio < 1.037, ratio


def _agent(tmp_path: Path, receiver: str = "simulated", sysid: int | None = None) -> object:
    from aoa_rescue.bus.broker import BrokerAddress
    from aoa_rescue.bus.reporter import Reporter
    from aoa_rescue.onboard.agent import Agent, AgentConfig
    from aoa_rescue.plan.scenario import load_scenario

    from .linkutil import ROOT

    sc = load_scenario(ROOT / "missions" / "single-drf.toml")
    team = sc.teams[0]
    er = team.explorers[0] if sysid is None else next(v for v in team.vehicles if v.sysid == sysid)
    op = "20261216-180000-abcdef"
    cfg = AgentConfig(
        sc, team, er, "udpout:127.0.0.1:9", BrokerAddress("127.0.0.1", 9), tmp_path, None, op, receiver
    )
    a = Agent(cfg)
    a.op, a.base_s = op, 1_800_000_000.0
    a.outbox = Outbox(tmp_path / "o.db", op, team.name, er.name, None)
    a.reporter = Reporter(cfg.broker, op, team.name, er.name)
    return a


def test_replayed_arrivals_become_reports_only_on_a_steady_hover(tmp_path: Path) -> None:
    """Arrivals from a JSON-lines log against a known flight: the approach (moving) is not measured, the hover
    is, each report carries its stop, the log's pulse and ToA, and the position interpolated to its instant."""
    from aoa_rescue.onboard.receivers import ReplayReceiver
    from aoa_rescue.onboard.stops import MissionCopy
    from aoa_rescue.plan.missions.items import Frame, MavCmd, MissionItem, e7

    a: Any = _agent(tmp_path, "replay:x")
    lat0, lon0 = 46.5190, 6.5670
    wp = MissionItem(
        MavCmd.NAV_WAYPOINT, Frame.GLOBAL_RELATIVE_ALT, 5.0, lat_e7=e7(lat0), lon_e7=e7(lon0), alt_m=30.0
    )
    a.autopilot.mission = MissionCopy({3: 0}, [wp, wp, wp, wp])
    a.autopilot.current_seq = 3
    boot0 = 10_000
    a.time.update(int(a.base_s * 1e6), boot0)  # boot 10 s = base
    for k in range(60):  # 12 s at 5 Hz: 4 s of approach from 8 m south at 2 m/s, then hovering
        t = k * 0.2
        north = -8.0 + 2.0 * t if t < 4.0 else 0.0
        v = 2.0 if t < 4.0 else 0.0
        a.track.add(Sample(boot0 + round(t * 1000), lat0 + north / 111_132.0, lon0, 30.0, v, 0.0, 0.0))
    log = tmp_path / "rx.jsonl"
    lines = [
        {"pulse": p, "unix_s": a.base_s + 0.5 + p, "toa_ps": 10**12 + p * 10**12 + 1234} for p in range(11)
    ]
    log.write_text("\n".join(json.dumps(x) for x in lines) + "\n\n")
    for arrival in ReplayReceiver(log).arrivals():
        a.hear(arrival)
    stored = a.outbox.range(1, 100)
    assert [r.pulse for r in stored] == [4, 5, 6, 7, 8, 9, 10]  # 0.5–3.5 s: moving at 2 m/s
    assert all(r.stop == 0 and r.toa_ps == 10**12 + r.pulse * 10**12 + 1234 for r in stored)
    assert all(abs(r.lat_deg - lat0) < 1e-8 for r in stored) and a.state.not_steady == 4
    assert [r.seq for r in stored] == list(range(1, 8))
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"pulse": 1}\n')
    with pytest.raises(ValueError, match=r"bad\.jsonl:1"):
        list(ReplayReceiver(bad).arrivals())


def test_no_measurement_outside_auto_or_away_from_the_stops_hover_item(tmp_path: Path) -> None:
    """Issue 22 §6: steady at a stop's position is not enough to begin it. In RTL (or any mode but AUTO)
    nothing is begun; in AUTO only on that stop's hover item: an explorer sent home that brakes near its
    next stop (current item: the RTL) measures nothing, as it did on ArduCopter. A stop being measured
    goes on whatever MISSION_CURRENT and the mode say by now (they move on as the hold ends, a message
    before the vehicle does: the hover's last pulses must not hang on when a message came)."""
    from aoa_rescue.onboard.receivers import Arrival
    from aoa_rescue.onboard.stops import MissionCopy
    from aoa_rescue.plan.missions.items import Frame, MavCmd, MissionItem, e7

    a: Any = _agent(tmp_path, "replay:x")
    lat0, lon0 = 46.5190, 6.5670
    wp = MissionItem(
        MavCmd.NAV_WAYPOINT, Frame.GLOBAL_RELATIVE_ALT, 5.0, lat_e7=e7(lat0), lon_e7=e7(lon0), alt_m=30.0
    )
    rtl = MissionItem(MavCmd.NAV_RETURN_TO_LAUNCH, Frame.MISSION)
    a.autopilot.mission = MissionCopy({2: 0, 3: 1}, [wp, wp, replace(wp, lat_e7=e7(lat0 - 1e-4)), wp, rtl])
    boot0 = 10_000
    a.time.update(int(a.base_s * 1e6), boot0)
    for k in range(100):  # 20 s hovering at stop 1's position
        a.track.add(Sample(boot0 + k * 200, lat0, lon0, 30.0))
    measured = []

    def pulse(p: int, mode: str, seq: int) -> None:
        a.autopilot.mode, a.autopilot.current_seq = mode, seq
        before = a.state.measured
        a.hear(Arrival(p, a.base_s + 0.5 + p, 10**12 + p * 10**12))
        if a.state.measured > before:
            measured.append(p)

    pulse(0, "RTL", 3)  # braking in RTL at the stop's position
    pulse(1, "AUTO", 4)  # AUTO, but the current item is the RTL: on its way home
    pulse(2, "AUTO", 3)  # the stop's hover item: measured
    pulse(3, "AUTO", 4)  # its hold has just ended, still there: measured
    pulse(4, "RTL", 4)  # and the mode has changed too: still the stop being measured
    assert measured == [2, 3, 4] and a.state.not_steady == 2


def test_a_lost_time_source_is_said(tmp_path: Path) -> None:
    """GNSS time stops arriving: within TIME_LOST_S the status says so (the STATUSTEXT goes the same way)."""
    from aoa_rescue import vclock
    from aoa_rescue.onboard.autopilot import TIME_LOST_S

    a: Any = _agent(tmp_path)

    async def main() -> tuple[str, str]:
        a.autopilot.last_time_s = asyncio.get_running_loop().time()
        a.time.update(int(1.8e15), 1000)
        task = asyncio.get_running_loop().create_task(a._health())
        await asyncio.sleep(2.0)
        first = a.reporter.health.get("time", "")
        await asyncio.sleep(TIME_LOST_S + 1.0)
        task.cancel()
        return first, a.reporter.health.get("time", "")

    first, later = vclock.run(main())
    assert first == "ok" and later == "no GNSS time"


@pytest.mark.skipif(MOSQUITTO is None, reason="mosquitto is not installed")
async def test_an_agent_trusts_only_a_claim_its_team_key_signed(tmp_path: Path) -> None:
    """Retained claims on a real broker: an unsigned one, a forged one (another key), one moved from
    another operation's topic, and two genuine ones of which the newest wins. Without a key (an
    operation that allows unsigned reports) the newest online claim of any kind would be taken."""
    from aoa_rescue.onboard.agent import find_operation
    from aoa_rescue.report import ground_status_topic, sign_claim

    key, other = b"k" * 32, b"x" * 32
    broker = Mosquitto(tmp_path)
    broker.start()
    try:
        claims = {
            "20261217-000000-aaaaaa": ({"state": "online", "started_s": 900.0}, None),  # unsigned
            "20261217-000000-bbbbbb": ({"state": "online", "started_s": 800.0}, other),  # forged
            "20261217-000000-cccccc": ({"state": "online", "started_s": 200.0}, key),  # genuine
            "20261217-000000-dddddd": ({"state": "online", "started_s": 100.0}, key),  # genuine, older
        }
        moved = sign_claim(
            ground_status_topic("20261217-000000-ffffff"),
            {"state": "online", "started_s": 700.0},
            {"alpha": key},
        )
        async with broker.address.client("setup", clean_session=True) as c:
            for op, (body, k) in claims.items():
                topic = ground_status_topic(op)
                signed = sign_claim(topic, body, {"alpha": k}) if k else body
                await c.publish(topic, json.dumps(signed).encode(), qos=1, retain=True)
            await c.publish(
                ground_status_topic("20261217-000000-eeeeee"), json.dumps(moved).encode(), qos=1, retain=True
            )
        got = await find_operation(broker.address, None, 10.0, team="alpha", key=key)
        assert got == ("20261217-000000-cccccc", 200.0)
        assert (await find_operation(broker.address, None, 10.0))[0] == "20261217-000000-aaaaaa"
        with pytest.raises(TimeoutError):  # the named operation's claim is forged: never taken
            await find_operation(broker.address, "20261217-000000-bbbbbb", 2.0, team="alpha", key=key)
    finally:
        broker.stop()


def test_a_resend_request_is_served_only_when_signed_for_this_vehicle(tmp_path: Path) -> None:
    """The agent re-sends from its outbox what a request signed with its team's key asks for; unsigned,
    forged, malformed, or signed for another vehicle's topic: refused and counted, nothing re-sent."""
    from aoa_rescue.report import control_sig, resend_topic

    a: Any = _agent(tmp_path)
    key = b"k" * 32
    a.cfg = replace(a.cfg, key=key)
    for p in range(1, 6):
        a.outbox.add(_m(p))
    sent: list[int] = []
    a.reporter.resend = lambda r: sent.append(r.seq)
    mine = resend_topic(a.op, a.cfg.team.name, a.cfg.vehicle.name)
    theirs = resend_topic(a.op, a.cfg.team.name, "cr")
    good = {"first": 2, "last": 3, "id": "a1", "t": 1_800_000_000.0}
    for body in (
        good,  # unsigned
        good | {"sig": control_sig(b"x" * 32, mine, good)},  # forged
        good | {"sig": control_sig(key, theirs, good)},  # another vehicle's
        {"first": "two"},
    ):
        a._resend(json.dumps(body).encode())
    assert sent == [] and a.state.refused_requests == 4
    a._resend(json.dumps(good | {"sig": control_sig(key, mine, good)}).encode())
    assert sent == [2, 3]
