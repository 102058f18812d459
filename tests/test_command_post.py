"""Issue 23 §3: two teams, each with its own ground station and broker, bridged to a command post that
watches both on one map page (``ground.command_post``). Real processes where the field has them: three
mosquittos (two team laptops, the command post), the bridges, each team's fake vehicles and agents; the
command post's link down for a minute mid-flight. Nothing is lost or stored twice: per team, the command
post's store holds exactly the team's reports, and its estimate crosses both bearings into one fix."""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import os
import pty
import re
import secrets
import sqlite3
import struct
import subprocess
import termios
import threading
from pathlib import Path

import aiohttp
import pytest
from textual.widgets import DataTable, Static

from aoa_rescue.console.command_post import CommandPostApp
from aoa_rescue.fusion.operation import fuse
from aoa_rescue.ground.command_post import CommandPost
from aoa_rescue.ground.service import Ground, prepare_operation
from aoa_rescue.plan.missions.output import prepare
from aoa_rescue.plan.scenario import load_scenario
from aoa_rescue.report import key_variable
from aoa_rescue.simulation.fleet import SimulatedFleet
from aoa_rescue.store import Store
from aoa_rescue.web.server import WebConfig

from .brokers import MOSQUITTO, Mosquitto, bridge_conf
from .linkutil import ROOT
from .test_run import with_free_ports

OUTAGE_S = 60.0
TEAMS = ("alpha", "bravo")


async def until(cond: object, timeout_s: float, what: str) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not cond():  # type: ignore[operator]
        assert loop.time() < deadline, f"not in {timeout_s:.0f} s: {what}"
        await asyncio.sleep(0.2)


def teams_file(text: str, keep: tuple[str, ...], tmp_path: Path) -> Path:
    """The scenario text with only the ``[[team]]`` tables of ``keep`` (the tables after them stay)."""
    head, *blocks = re.split(r"(?m)^(?=\[)", text)
    kept = [
        b for b in blocks if not b.startswith("[[team]]") or re.search(rf'name = "({"|".join(keep)})"', b)
    ]
    path = tmp_path / f"{'-'.join(keep)}.toml"
    path.write_text(head + "".join(kept))
    return path


async def fly(g: Ground) -> None:
    assert all(o.ok for o in await g.upload())
    assert await g.start()
    await g.wait_complete(g.flight_timeout_s())
    await g.drain()


@pytest.mark.slow
@pytest.mark.timeout(420)
@pytest.mark.skipif(MOSQUITTO is None, reason="mosquitto not installed (.ci/run installs it)")
async def test_two_teams_bridged_to_a_command_post_lose_nothing_across_an_outage(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from aoa_rescue.cli import main

    text = with_free_ports("demo", tmp_path).read_text()
    files = {k: teams_file(text, k, tmp_path) for k in (TEAMS, ("alpha",), ("bravo",))}
    whole = load_scenario(files[TEAMS])  # the command post's: both teams
    keys = {t: secrets.token_bytes(32) for t in TEAMS}  # each team's; the command post holds both
    for t, k in keys.items():
        monkeypatch.setenv(key_variable(t), k.hex())
    cp_broker = Mosquitto(tmp_path / "cp")
    cp_broker.start()
    laptops = {t: Mosquitto(tmp_path / t, extra=bridge_conf(cp_broker.port, f"cp-{t}")) for t in TEAMS}
    for b in laptops.values():
        b.start()
    try:
        grounds = {}
        for t in TEAMS:  # each team's ground drives its own operation on its own broker
            s = load_scenario(files[(t,)])  # a team's laptop has its own scenario
            out = tmp_path / f"ground-{t}"
            grounds[t] = Ground(
                prepare_operation(s, out), out, fleet=SimulatedFleet(s), broker=laptops[t].address.url
            )
        async with grounds["alpha"] as ga, grounds["bravo"] as gb:
            assert ga.op != gb.op
            clocks = {"alpha": ga.clock, "bravo": gb.clock}  # a simulation's time runs at 10×
            app = CommandPostApp(
                lambda: CommandPost(
                    prepare(whole), tmp_path / "cp-out", cp_broker.address, keys, clocks=clocks
                ),
                WebConfig(port=0),
            )
            async with app.run_test(size=(80, 24)):  # the command post's console, and its map page
                await app.wait_ready()
                cp, page = app.post, app.page
                assert cp is not None and page is not None
                await until(lambda: set(cp.watches) == set(TEAMS), 30, "the command post finds both claims")
                assert {t: w.op for t, w in cp.watches.items()} == {"alpha": ga.op, "bravo": gb.op}
                flights = asyncio.gather(fly(ga), fly(gb))

                def cp_accepted(t: str) -> int:
                    return cp.watches[t].collector.counts["accepted"]

                await until(
                    lambda: all(cp_accepted(t) >= 20 for t in TEAMS), 120, "reports at the command post"
                )
                cp_broker.stop()  # the command post's link goes down mid-flight
                before = {t: cp_accepted(t) for t in TEAMS}
                await asyncio.sleep(OUTAGE_S)
                cp_broker.start()
                await flights  # each team flew and collected everything on its own
                assert ga.collector is not None and gb.collector is not None
                team_reports = {"alpha": ga.collector, "bravo": gb.collector}
                await until(
                    lambda: all(cp_accepted(t) == len(team_reports[t].reports) for t in TEAMS),
                    90,
                    "the command post catches up",
                )
                # the flights went on through the outage: the bridges queued what the teams measured
                assert all(len(team_reports[t].reports) > before[t] + 20 for t in TEAMS), before
                for t in TEAMS:  # nothing lost, nothing stored twice: the same signed reports
                    w = cp.watches[t]
                    mine = {r.key for r in w.store.reports()}
                    theirs = {r.key for r in team_reports[t].reports}
                    assert mine == theirs and w.store.count() == len(theirs), t
                await until(lambda: cp.estimate is not None and cp.estimate.fix is not None, 10, "a fix")
                all_reports = [*ga.collector.reports, *gb.collector.reports]
                expected = fuse(whole, all_reports, cp.planned)
                await until(
                    lambda: cp.estimate is not None and cp.estimate.to_json() == expected.to_json(),
                    10,
                    "the command post's estimate is both teams' reports fused",
                )
                # the console: every vehicle of both teams, both bearings, the fix, the next team's site
                panel = app.query_one("#estimate", Static)
                await until(lambda: "fix 46.5" in str(panel.render()), 10, "the console shows the fix")
                text = str(panel.render())
                assert all(re.search(rf"{t}\s+\d+\.\d\d°±\d\.\d\d", text) for t in TEAMS), text
                table = app.query_one("#vehicles", DataTable)
                assert table.row_count == 6
                assert str(table.get_cell("bravo/er1", "miss")) == "0"
                await until(lambda: "n accept · d dismiss" in str(panel.render()), 20, "a next site")
                await app.run_action("site('accept_site')")
                await until(lambda: (tmp_path / "cp-out" / "dispatch-teams.toml").is_file(), 15, "accepted")
                async with aiohttp.ClientSession() as http:  # the map page: every team, read-only
                    async with http.get(f"{page.origin}/api/state") as r:
                        st = await r.json()
                    kinds = [f["properties"]["kind"] for f in st["map"]["features"]]
                    assert kinds.count("wedge") == 2 and kinds.count("fix") == 1
                    assert st["read_only"] and st["command_post"]
                    assert [a["name"] for a in st["actions"]] == ["accept_site", "dismiss_site"]
                    assert st["op"] == f"alpha {ga.op} · bravo {gb.op}"
                    async with http.post(
                        f"{page.origin}/api/action/start", json={"confirm": True}
                    ) as r:  # flying is each team's ground station's
                        assert r.status == 403
        with Store(tmp_path / "cp-out" / f"alpha-{ga.op}.db") as st_cp:
            assert st_cp.meta("operation_id") == ga.op and st_cp.count() == len(team_reports["alpha"].reports)
        # replayed together, the two teams' own stores and the command post's two give the same fix
        cp_stores = [tmp_path / "cp-out" / f"{t}-{g.op}.db" for t, g in (("alpha", ga), ("bravo", gb))]
        laptop_stores = [tmp_path / f"ground-{t}" / "operation.db" for t in TEAMS]
        fixes = []
        for stores in (cp_stores, laptop_stores):
            assert main(["replay", *map(str, stores)]) == 0
            out = capsys.readouterr().out
            assert "2 stores fused" in out, out
            fixes.append(next(line for line in out.splitlines() if line.startswith("fix: ")))
        assert fixes[0] == fixes[1] and fixes[0].startswith(f"fix: {expected.fix.lat_deg:.6f}")  # type: ignore[union-attr]
    finally:
        for b in laptops.values():
            b.stop()
        cp_broker.stop()


def test_the_command_post_command_refuses_bad_input_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from aoa_rescue.cli import main

    scenario = str(ROOT / "missions" / "demo.toml")
    for t in ("alpha", "bravo", "charlie"):
        monkeypatch.delenv(key_variable(t), raising=False)
    cases = [
        (["--broker", "mqtt://127.0.0.1:1", "--observe", "Command Post"], "--observe must be 1–32 lowercase"),
        ([], "command-post needs the command post's broker"),
        (["--broker", "mqtt://127.0.0.1:1"], "no report key in $AOA_REPORT_KEY_ALPHA"),
        (["--broker", "ftp://x"], "mqtt"),
    ]
    for extra, said in cases:
        assert main(["command-post", scenario, "--out", str(tmp_path), *extra]) == 2, extra
        err = capsys.readouterr().err
        assert said in err and len(err.strip().splitlines()) == 1, (extra, err)
    for t in ("alpha", "bravo", "charlie"):  # with every key, the map page's flags are read (as console's)
        monkeypatch.setenv(key_variable(t), secrets.token_bytes(32).hex())
    web = ["--broker", "mqtt://127.0.0.1:1", "--web", "--listen", "nowhere"]
    assert main(["command-post", scenario, "--out", str(tmp_path), *web]) == 2
    err = capsys.readouterr().err
    assert "--listen must be IP:PORT" in err and len(err.strip().splitlines()) == 1, err
    from aoa_rescue.bus.broker import BrokerAddress
    from aoa_rescue.errors import AoaRescueError

    with pytest.raises(AoaRescueError, match=r"every team's report key .* none for bravo, charlie"):
        CommandPost(
            prepare(load_scenario(scenario)), tmp_path, BrokerAddress("127.0.0.1", 1), {"alpha": b"a" * 32}
        )


@pytest.mark.skipif(MOSQUITTO is None, reason="mosquitto not installed (.ci/run installs it)")
async def test_the_command_post_follows_only_claims_its_teams_keys_signed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Retained claims on the command post's broker: for alpha a genuine one and a newer forged one (another
    key), for bravo only one signed with alpha's key. The command post watches alpha's genuine operation
    and says that bravo has none; nothing is collected from a claim no team's own key signed."""
    import json

    from aoa_rescue.ground import command_post
    from aoa_rescue.report import ground_status_topic, sign_claim

    monkeypatch.setattr(command_post, "CLAIM_WAIT_S", 1.0)
    whole = load_scenario(teams_file(with_free_ports("demo", tmp_path).read_text(), TEAMS, tmp_path))
    keys = {"alpha": b"a" * 32, "bravo": b"b" * 32}
    claims = {
        "20261218-000000-aaaaaa": (100.0, {"alpha": keys["alpha"]}),  # alpha's, genuine
        "20261218-000000-ffffff": (900.0, {"alpha": b"f" * 32}),  # newer, forged
        "20261218-000000-bbbbbb": (500.0, {"bravo": keys["alpha"]}),  # "bravo's", alpha's key
    }
    broker = Mosquitto(tmp_path / "cp")
    broker.start()
    try:
        async with broker.address.client("setup", clean_session=True) as c:
            for op, (started, signing) in claims.items():
                topic = ground_status_topic(op)
                body = sign_claim(topic, {"state": "online", "started_s": started}, signing)
                await c.publish(topic, json.dumps(body).encode(), qos=1, retain=True)
        async with CommandPost(prepare(whole), tmp_path / "out", broker.address, keys) as cp:
            await until(lambda: "alpha" in cp.watches, 15, "alpha's genuine claim is found")
            assert cp.watches["alpha"].op == "20261218-000000-aaaaaa"
            said = "bravo: no ground station of this team claims an operation yet"
            await until(lambda: any(e.text == said for e in cp.events), 15, "bravo's missing claim is said")
            assert "bravo" not in cp.watches and cp.op == "alpha 20261218-000000-aaaaaa"
    finally:
        broker.stop()


def in_a_terminal(
    args: list[str], env: dict[str, str], screen: bytearray
) -> tuple[subprocess.Popen[bytes], int]:
    """Start a console program on a pseudo-terminal of its own (110 × 30), as an operator's terminal runs
    it; a thread reads the screen into ``screen`` (its last 64 KiB) so the program never blocks on it.
    Returns the process and the terminal's master side (closed by the caller)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 110, 0, 0))
    proc = subprocess.Popen(
        args, stdin=slave, stdout=slave, stderr=slave, env=env | {"TERM": "xterm-256color"}, close_fds=True
    )
    os.close(slave)

    def drain() -> None:
        with contextlib.suppress(OSError):
            while chunk := os.read(master, 65536):
                screen.extend(chunk)
                del screen[:-65536]

    threading.Thread(target=drain, daemon=True).start()
    return proc, master


def stored(path: Path, table: str, where: str = "") -> int:
    """Rows of one table of a store another process writes (read-only; 0 before the file exists)."""
    if not path.is_file():
        return 0
    with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5)) as db:
        try:
            return int(db.execute(f"SELECT count(*) FROM {table} {where}").fetchone()[0])
        except sqlite3.OperationalError:  # the schema not written yet
            return 0


@pytest.mark.slow
@pytest.mark.timeout(300)
@pytest.mark.skipif(MOSQUITTO is None, reason="mosquitto not installed (.ci/run installs it)")
async def test_the_command_post_killed_in_a_flood_and_restarted_loses_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The command post as the incident commander runs it: ``aoa-rescue command-post`` on a terminal of
    its own, across a bridge from alpha's laptop. Mid-flight an attacker on the command post's network
    floods its broker (1,500 malformed reports and 500 signed with another key, on alpha's operation);
    the command post is SIGKILLed while it is storing the flood's rejections, and started again. Its
    persistent session kept what came meanwhile: its store ends holding exactly alpha's reports, once
    each, the flood counted as rejections, and the restarted process still running."""
    import dataclasses
    import signal
    import sys

    import aiomqtt

    from aoa_rescue.report import toa_topic

    text = with_free_ports("demo", tmp_path).read_text()
    alpha = teams_file(text, ("alpha",), tmp_path)
    key = secrets.token_bytes(32)
    monkeypatch.setenv(key_variable("alpha"), key.hex())
    cp_broker = Mosquitto(tmp_path / "cp")
    cp_broker.start()
    laptop = Mosquitto(tmp_path / "laptop", extra=bridge_conf(cp_broker.port, "cp-alpha"))
    laptop.start()
    out = tmp_path / "cp-out"
    args = [sys.executable, "-m", "aoa_rescue.cli", "command-post", str(alpha), "--broker"]
    args += [cp_broker.address.url, "--out", str(out)]
    env = dict(os.environ)
    screen = bytearray()  # what the command post's terminal shows (said when a wait fails)
    procs: list[tuple[subprocess.Popen[bytes], int]] = [in_a_terminal(args, env, screen)]

    async def seen(cond: object, timeout_s: float, what: str) -> None:
        try:
            await until(cond, timeout_s, what)
        except AssertionError as exc:  # with what the command post's terminal showed last
            text = re.sub(rb"\x1b\[[0-9;?]*[A-Za-z]|\x1b[()][A-Z0-9]", b"", bytes(screen)).decode(
                errors="replace"
            )
            raise AssertionError(f"{exc}; its terminal: {text[-1500:]!r}") from None

    try:
        s = load_scenario(alpha)
        g = Ground(
            prepare_operation(s, tmp_path / "ground"),
            tmp_path / "ground",
            fleet=SimulatedFleet(s),
            broker=laptop.address.url,
        )
        async with g:
            db = out / f"alpha-{g.op}.db"
            flight = asyncio.ensure_future(fly(g))
            await seen(
                lambda: stored(db, "reports", "WHERE vehicle = 'er1'") >= 1,
                120,
                "reports at the command post",
            )
            assert g.collector is not None
            genuine = next(r for r in g.collector.reports if r.vehicle == "er1")
            topic = toa_topic(g.op, "alpha", "er1")
            async with aiomqtt.Client("127.0.0.1", cp_broker.port, identifier="attacker") as c:
                for i in range(1500):
                    await c.publish(topic, b"not json %d" % i, qos=1)
                for i in range(500):
                    forged = dataclasses.replace(genuine, toa_ps=genuine.toa_ps + i + 1, sig=None)
                    await c.publish(topic, forged.signed(b"f" * 32).to_json(), qos=1)
            await seen(lambda: stored(db, "rejections") >= 200, 60, "the flood is being stored")
            procs[0][0].send_signal(signal.SIGKILL)  # mid-flood: some stored, some only delivered
            procs[0][0].wait(10)
            await asyncio.sleep(3.0)  # the flight goes on; the broker keeps the session's messages
            procs.append(in_a_terminal(args, env, screen))
            await asyncio.wait_for(flight, 200)
            team = {r.key for r in g.collector.reports}
            await seen(
                lambda: stored(db, "reports") == len(team), 90, "the restarted command post catches up"
            )
            # the flood's tail may be stored after the team's last report (seen under load: the forged ones
            # stored until half a second after it, and the 500th not yet when the reports were all in)
            await seen(
                lambda: stored(db, "rejections", "WHERE reason = 'bad_signature'") >= 500,
                60,
                "every forged report counted",
            )
            assert procs[1][0].poll() is None, "the restarted command post is running"
        with Store(db) as st:
            assert {r.key for r in st.reports()} == team and st.count() == len(team)
        assert stored(db, "rejections", "WHERE reason = 'malformed'") >= 1000  # stored up to 1,000 a reason
        assert stored(db, "rejections", "WHERE reason = 'bad_signature'") >= 500
    finally:
        for proc, master in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
            os.close(master)
        laptop.stop()
        cp_broker.stop()
