"""Issue 23 §3: a command post across a bridge. Each team's laptop runs its own mosquitto; the command
post runs another; a mosquitto bridge (``tests.brokers.bridge_conf``, ``docs/field.md``) carries the
operation's topics both ways and queues while the link is down. Both sides collect into their own store:
the team keeps working through an outage, the command post catches up when the link is back, and the
two stores hold the same reports (a report's key is its team, vehicle and seq, signed at the source)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from aoa_rescue.aio import cancel_and_wait
from aoa_rescue.plan.planning import plan_scenario
from aoa_rescue.plan.scenario import load_scenario
from aoa_rescue.simulation.synthetic import synthetic_reports
from aoa_rescue.store import Store

from .brokers import MOSQUITTO, Mosquitto, bridge_conf
from .linkutil import ROOT
from .test_bus import collector, reporters_for, running, until

OUTAGE_S = 60.0  # the command post's link down for a minute mid-flight


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.skipif(MOSQUITTO is None, reason="mosquitto not installed (.ci/run installs it)")
async def test_a_bridged_command_post_loses_nothing_across_a_minute_long_outage(tmp_path: Path) -> None:
    s = load_scenario(ROOT / "missions" / "single-trf.toml")
    tp = plan_scenario(s).teams[0]
    assert s.simulation.emitter is not None
    reports = synthetic_reports(tp.team, tp, s.simulation.emitter, s.simulation, np.random.default_rng(9))
    planned = {tp.team.name: tp.stops}
    cp = Mosquitto(tmp_path / "cp")
    cp.start()
    team = Mosquitto(tmp_path / "team", extra=bridge_conf(cp.port, "team-alpha"))
    team.start()
    try:
        with Store(tmp_path / "team.db") as st_team, Store(tmp_path / "cp.db") as st_cp:
            col_team = collector(s, st_team, team.address, planned)
            # the team's ground drives (it claims the operation); the command post observes, with a
            # persistent session of its own so its broker keeps what arrives while it reconnects
            col_cp = collector(s, st_cp, cp.address, planned, read_only=True, observer_session="cp")
            async with running(col_team.run), running(col_cp.run):
                await asyncio.wait_for(asyncio.gather(col_team.connected.wait(), col_cp.connected.wait()), 10)
                reps = reporters_for(s, team.address)  # the agents publish to their team's broker only
                tasks = [asyncio.create_task(r.run()) for r in reps.values()]
                try:
                    half = len(reports) // 2
                    for r in reports[:half]:
                        reps[r.vehicle].submit(r)
                    await until(lambda: col_cp.counts["accepted"] == half, 30)  # across the bridge
                    cp.stop()  # the link to the command post goes down
                    await until(lambda: not col_cp.connected.is_set(), 10)
                    for r in reports[half:]:
                        reps[r.vehicle].submit(r)
                    await until(lambda: col_team.counts["accepted"] == len(reports), 30)  # the team goes on
                    await until(
                        lambda: all(not r.pending for r in reps.values()), 30
                    )  # acknowledged by its broker
                    await asyncio.sleep(OUTAGE_S)
                    assert col_cp.counts["accepted"] == half  # nothing reached the command post meanwhile
                    cp.start()  # the link is back: the bridge delivers what it queued
                    await until(lambda: col_cp.counts["accepted"] == len(reports), 60)
                finally:
                    await cancel_and_wait([*tasks])
            assert st_team.count() == st_cp.count() == len(reports)  # nothing lost, nothing stored twice
            keys = {(r.team, r.vehicle, r.seq) for r in st_team.reports()}
            assert keys == {(r.team, r.vehicle, r.seq) for r in st_cp.reports()}
            a, b = col_cp.fuse_now().teams[0], col_team.fuse_now().teams[0]  # one estimate, either side
            assert (a.bearing_deg, a.std_deg) == (b.bearing_deg, b.std_deg)
    finally:
        team.stop()
        cp.stop()


def test_an_observer_name_is_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``collect --observe NAME`` names an MQTT session: anything but a short plain name is one line, exit 2."""
    from aoa_rescue.cli import main

    args = ["collect", str(ROOT / "missions" / "single-trf.toml"), "--db", str(tmp_path / "cp.db")]
    args += ["--op", "op1", "--broker", "mqtt://127.0.0.1:1", "--observe", "Command Post"]
    assert main(args) == 2
    assert "--observe must be 1–32 lowercase letters" in capsys.readouterr().err
