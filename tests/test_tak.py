"""The TAK feed: Cursor-on-Target events decoded by takproto (TAK's protocol library, not ours), sent over
UDP, TCP and TLS with a client certificate to local listeners, re-sent and reconnected."""

from __future__ import annotations

import asyncio
import contextlib
import math
import shutil
import ssl
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import takproto
from pyproj import Geod

from aoa_rescue.fusion.operation import OperationEstimate
from aoa_rescue.ground.mapping import WEDGE_REACH
from aoa_rescue.ground.tak import FIX_TYPE, LINE_TYPE, TakFeed, cot_events
from aoa_rescue.plan.missions.output import MissionSet, prepare
from aoa_rescue.plan.scenario import ScenarioError, TakConfig, load_scenario, parse_scenario

from .certs import make_certs
from .linkutil import ROOT
from .test_exports import TARGET, _estimate

GEOD = Geod(ellps="WGS84")
needs_openssl = pytest.mark.skipif(
    shutil.which("openssl") is None, reason="openssl not installed (.ci/run installs it)"
)


def decode(xml: bytes) -> takproto.TakMessage:
    msg = takproto.parse_proto(takproto.xml2proto(xml.decode()))
    assert msg is not None
    return msg


@pytest.fixture
def demo() -> MissionSet:
    return prepare(load_scenario(ROOT / "missions" / "demo.toml"))


def test_the_fix_and_the_bearings_decode_with_takproto(demo: MissionSet) -> None:
    est = _estimate(demo, std_deg=0.5)
    events = [decode(e).cotEvent for e in cot_events(demo.scenario.teams, est, "op1", stale_s=90)]
    assert [e.type for e in events] == [LINE_TYPE] * 3 + [FIX_TYPE]
    fix = events[-1]
    assert fix.uid == "aoa-rescue-op1-fix" and fix.how == "m-f"
    assert (fix.lat, fix.lon) == pytest.approx((TARGET.lat_deg, TARGET.lon_deg), abs=2e-7)  # 7 decimals: 1 cm
    assert est.fix is not None
    assert fix.ce == pytest.approx(
        est.fix.ellipse.semi_major_m, abs=0.01
    )  # the circle that holds the ellipse
    assert fix.staleTime - fix.sendTime == 90_000
    remarks = ET.fromstring(f"<d>{fix.detail.xmlDetail}</d>").findtext("remarks") or ""
    assert "95 % ellipse 9.8 × 3.7 m" in remarks and fix.detail.contact.callsign == "AoA fix ±10 m"
    for ev, tm in zip(events[:3], demo.teams, strict=True):
        c = tm.team.center
        assert ev.uid == f"aoa-rescue-op1-bearing-{tm.team.name}"
        assert (ev.lat, ev.lon) == pytest.approx((c.lat_deg, c.lon_deg), abs=2e-7)
        detail = ET.fromstring(f"<detail>{ev.detail.xmlDetail}</detail>")
        links = [tuple(map(float, x.get("point", "").split(","))) for x in detail.iter("link")]
        assert links[0] == pytest.approx((c.lat_deg, c.lon_deg), abs=2e-7)
        az, _, dist = GEOD.inv(c.lon_deg, c.lat_deg, links[1][1], links[1][0])
        az_t, _, d_t = GEOD.inv(c.lon_deg, c.lat_deg, TARGET.lon_deg, TARGET.lat_deg)
        assert (az - az_t + 180) % 360 - 180 == pytest.approx(0.0, abs=0.01)  # the line points at the target
        assert dist == pytest.approx(WEDGE_REACH * d_t, rel=0.002)
        assert (
            ev.detail.contact.callsign.startswith(f"{tm.team.name} bearing ")
            and "± 0.5°" in ev.detail.contact.callsign
        )
    assert cot_events(demo.scenario.teams, None, "op1", 90) == []


class Listener:
    """A local TAK endpoint: UDP datagrams, or a TCP/TLS stream of concatenated events."""

    def __init__(self) -> None:
        self.events: list[bytes] = []
        self.connections = 0
        self.writers: list[asyncio.StreamWriter] = []
        self._buf = b""

    def feed(self, data: bytes) -> None:
        self._buf += data
        while b"</event>" in self._buf:
            one, self._buf = self._buf.split(b"</event>", 1)
            self.events.append(one.strip() + b"</event>")

    async def serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        self.writers.append(writer)
        try:
            while data := await reader.read(65536):
                self.feed(data)
        except (ConnectionError, ssl.SSLError):
            pass
        finally:
            writer.close()

    def fixes(self) -> list[takproto.TakMessage]:
        return [m for m in map(decode, self.events) if m.cotEvent.type == FIX_TYPE]


async def until(cond: object, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():  # type: ignore[operator]
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(0.05)


async def test_udp_feed_sends_new_estimates_at_once_and_unchanged_ones_each_period(demo: MissionSet) -> None:
    got = Listener()

    class Proto(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, _addr: object) -> None:
            got.feed(data)

    transport, _ = await asyncio.get_running_loop().create_datagram_endpoint(
        Proto, local_addr=("127.0.0.1", 0)
    )
    port = transport.get_extra_info("sockname")[1]
    state: dict[str, OperationEstimate | None] = {"est": None}
    logs: list[str] = []
    cfg = TakConfig(url=f"udp://127.0.0.1:{port}", stale_s=30, period_s=1.0)
    try:
        async with TakFeed(
            cfg, demo.scenario.teams, "op2", lambda: state["est"], lambda _l, t: logs.append(t)
        ) as feed:
            await until(lambda: feed.looks >= 3, 5)  # connected, and it has looked (and found nothing) thrice
            assert got.events == []  # nothing to say before there is an estimate
            state["est"] = _estimate(demo, std_deg=1.0)
            await until(lambda: len(got.fixes()) == 1, 5)
            t0 = time.monotonic()
            await until(lambda: len(got.fixes()) == 2, 5)  # the same estimate again, one period later
            assert time.monotonic() - t0 > 0.6
            state["est"] = _estimate(demo, std_deg=0.25)
            await until(
                lambda: any("± 0.2°" in decode(e).cotEvent.detail.contact.callsign for e in got.events), 2
            )
            await until(lambda: len(got.events) == feed.sent, 2)  # every datagram sent arrives (loopback)
            assert feed.failures == 0 and not logs
    finally:
        transport.close()


@pytest.mark.slow
@needs_openssl
async def test_tls_feed_with_a_client_certificate_and_a_reconnect(demo: MissionSet, tmp_path: Path) -> None:
    c = make_certs(tmp_path)
    server_ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH, cafile=str(c["ca.pem"]))
    server_ctx.load_cert_chain(c["server.pem"], c["server.key"])
    server_ctx.verify_mode = ssl.CERT_REQUIRED  # a TAK server admits only clients with a certificate
    got = Listener()
    server = await asyncio.start_server(got.serve, "127.0.0.1", 0, ssl=server_ctx)
    port = server.sockets[0].getsockname()[1]
    est = _estimate(demo)
    logs: list[str] = []
    cfg = TakConfig(
        url=f"tls://127.0.0.1:{port}",
        stale_s=30,
        period_s=0.5,
        cert_file=str(c["client.pem"]),
        key_file=str(c["client.key"]),
        ca_file=str(c["ca.pem"]),
    )
    async with TakFeed(cfg, demo.scenario.teams, "op3", lambda: est, lambda _l, t: logs.append(t)) as feed:
        await until(lambda: len(got.fixes()) >= 1)
        (fix,) = got.fixes()[:1]
        assert fix.cotEvent.uid == "aoa-rescue-op3-fix"
        assert math.isclose(fix.cotEvent.lat, TARGET.lat_deg, abs_tol=2e-7)
        server.close()  # the TAK server goes away, and comes back on the same port
        for w in got.writers:
            w.close()
        await server.wait_closed()
        await until(lambda: any(t.endswith("retrying") for t in logs), 20)
        server = await asyncio.start_server(got.serve, "127.0.0.1", port, ssl=server_ctx)
        await until(lambda: got.connections >= 2, 40)
        n = len(got.fixes())
        await until(lambda: len(got.fixes()) > n, 10)
        await until(lambda: any(t.endswith("connected") for t in logs), 10)  # said once it has held 2 s
        assert feed.failures >= 1
    server.close()


@pytest.mark.slow
@needs_openssl
async def test_a_client_without_the_certificate_is_refused_and_retried_not_fatal(
    demo: MissionSet, tmp_path: Path
) -> None:
    c = make_certs(tmp_path)
    server_ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH, cafile=str(c["ca.pem"]))
    server_ctx.load_cert_chain(c["server.pem"], c["server.key"])
    server_ctx.verify_mode = ssl.CERT_REQUIRED
    got = Listener()
    server = await asyncio.start_server(got.serve, "127.0.0.1", 0, ssl=server_ctx)
    port = server.sockets[0].getsockname()[1]
    logs: list[str] = []
    # a client certificate the server's CA did not sign: the handshake fails, the feed says so and retries
    (tmp_path / "other").mkdir()
    other = make_certs(tmp_path / "other")
    cfg = TakConfig(
        url=f"tls://127.0.0.1:{port}", cert_file=str(other["client.pem"]), key_file=str(other["client.key"]),
        ca_file=str(c["ca.pem"]),
    )  # fmt: skip
    async with TakFeed(
        cfg, demo.scenario.teams, "op4", lambda: _estimate(demo), lambda _l, t: logs.append(t)
    ) as feed:
        await until(lambda: feed.failures >= 1 or bool(logs), 20)
        await asyncio.sleep(0.5)
        assert got.fixes() == []
        assert len([t for t in logs if "TAK" in t]) == 1  # said once, not once per retry
    server.close()


@pytest.mark.parametrize(
    ("tak", "says"),
    [
        ('url = "http://x:1"', "tak.url: must be udp://HOST:PORT"),
        ('url = "tls://127.0.0.1:8089"', "tak.cert_file: a tls:// TAK server needs the client certificate"),
        (
            'url = "udp://239.2.3.1:6969"\nstale_s = 5\nperiod_s = 10',
            "tak.period_s: must be shorter than stale_s",
        ),
        ('url = "udp://239.2.3.1:6969"\nca_file = "ca.pem"', "tak.ca_file: only a tls:// TAK server uses it"),
        ('url = "udp://239.2.3.1:6969"\ncolour = "red"', "tak.colour: unknown key"),
    ],
)
def test_bad_tak_settings_are_named(tak: str, says: str) -> None:
    import tomllib

    data = tomllib.loads((ROOT / "missions" / "single-trf.toml").read_text() + f"\n[tak]\n{tak}\n")
    with pytest.raises(ScenarioError) as e:
        parse_scenario(data, source="s.toml", name="s")
    assert any(says in p for p in e.value.problems), e.value.problems


async def test_tcp_feed_to_a_plain_tak_server(demo: MissionSet) -> None:
    got = Listener()
    server = await asyncio.start_server(got.serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    cfg = TakConfig(url=f"tcp://127.0.0.1:{port}", stale_s=30, period_s=0.5)
    async with TakFeed(cfg, demo.scenario.teams, "op5", lambda: _estimate(demo), lambda _l, _t: None):
        await until(lambda: len(got.fixes()) >= 2)  # sent, then sent again one period later
    server.close()
    (first, *_) = got.fixes()
    assert (
        first.cotEvent.uid == "aoa-rescue-op5-fix"
        and first.cotEvent.staleTime - first.cotEvent.sendTime == 30_000
    )


async def test_multicast_feed_as_atak_listens_for_it(demo: MissionSet) -> None:
    """ATAK's default: UDP multicast (239.2.3.1:6969 in the field); here a group on the loopback interface
    (``tak.interface = "127.0.0.1"``, TTL 1: nothing leaves the machine), a member socket decoding."""
    import socket
    import struct

    group = "239.2.3.1"
    rs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    rs.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    rs.bind((group, 0))
    port = rs.getsockname()[1]
    rs.setsockopt(
        socket.IPPROTO_IP,
        socket.IP_ADD_MEMBERSHIP,
        struct.pack("4s4s", socket.inet_aton(group), socket.inet_aton("127.0.0.1")),
    )
    rs.setblocking(False)
    got = Listener()
    cfg = TakConfig(url=f"udp://{group}:{port}", stale_s=30, period_s=0.5, interface="127.0.0.1")
    try:
        async with TakFeed(cfg, demo.scenario.teams, "op6", lambda: _estimate(demo), lambda _l, _t: None):
            loop = asyncio.get_running_loop()
            deadline = time.monotonic() + 10
            while not got.fixes():
                assert time.monotonic() < deadline, "nothing on the multicast group"
                got.feed(await asyncio.wait_for(loop.sock_recv(rs, 65536), 10))
    finally:
        rs.close()
    assert got.fixes()[0].cotEvent.uid == "aoa-rescue-op6-fix"


@pytest.mark.parametrize(
    ("key", "says"),
    [
        ("stop_at_std_deg = -1", "team[0].stop_at_std_deg"),
        ('stop_at_std_deg = "low"', "team[0].stop_at_std_deg"),
        ("replan_after_stops = 0", "team[0].replan_after_stops"),
        ("replan_after_stops = 1.5", "team[0].replan_after_stops"),
    ],
)
def test_bad_adaptive_settings_are_named(key: str, says: str) -> None:
    import tomllib

    text = (ROOT / "missions" / "single-trf.toml").read_text().replace("hover_s = 5", f"hover_s = 5\n{key}")
    with pytest.raises(ScenarioError) as e:
        parse_scenario(tomllib.loads(text), source="s.toml", name="s")
    assert any(p.startswith(says) for p in e.value.problems), e.value.problems


def _taky() -> str | None:
    """The taky TAK server's executable (``make test-all`` installs it into the venv), or None."""
    here = Path(sys.executable).parent / "taky"
    return str(here) if here.exists() else shutil.which("taky")


def _free_tcp_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _connect_when_listening(
    port: int, ctx: ssl.SSLContext | None, timeout_s: float = 20.0
) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """Connect to taky's CoT port: it logs "Listening for …" *before* it binds (``taky/cot/server.py``),
    so on a loaded machine the first connect after the line was refused. Retried until it listens."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while True:
        try:
            return await asyncio.open_connection("127.0.0.1", port, ssl=ctx)
        except ConnectionRefusedError:
            if asyncio.get_running_loop().time() > deadline:
                raise
            await asyncio.sleep(0.1)


@pytest.mark.slow
@pytest.mark.skipif(_taky() is None, reason="taky not installed (make test-all installs it)")
@pytest.mark.parametrize("mode", ["tcp", pytest.param("tls", marks=needs_openssl)])
async def test_a_real_tak_server_relays_our_events_to_another_client(
    demo: MissionSet, tmp_path: Path, mode: str
) -> None:
    """Issue 23 §4: taky (a TAK server from PyPI) on 127.0.0.1, over TCP and over TLS with client
    certificates. Our feed connects as a client; a second client, connected first, receives through the
    server every bearing, the fix and the search area's shapes, and takproto decodes them."""
    import subprocess

    taky = _taky()
    assert taky is not None
    port, mon = _free_tcp_port(), _free_tcp_port()
    c = make_certs(tmp_path) if mode == "tls" else {}
    ssl_section = (
        "enabled = true\nclient_cert_required = true\n"
        f"ca = {c['ca.pem']}\nca_key = {c['ca.key']}\ncert = {c['server.pem']}\nkey = {c['server.key']}\n"
        f"cert_db = {tmp_path / 'cert-db.txt'}\n"
        if c
        else "enabled = false\n"
    )
    (tmp_path / "taky.conf").write_text(
        f"[taky]\nhostname = 127.0.0.1\nnode_id = TEST\nbind_ip = 127.0.0.1\nroot_dir = {tmp_path}\n\n"
        f"[cot_server]\nport = {port}\nmon_ip = 127.0.0.1\nmon_port = {mon}\n\n"
        f"[dp_server]\nupload_path = {tmp_path / 'dp'}\n\n[ssl]\n{ssl_section}"
    )
    log = (tmp_path / "taky.log").open("w")
    server = subprocess.Popen([taky, "-c", str(tmp_path / "taky.conf"), "-l", "info"], stdout=log, stderr=log)
    try:
        await until(
            lambda: (
                f"Listening for {'ssl' if c else 'tcp'} on 127.0.0.1:{port}"
                in (tmp_path / "taky.log").read_text()
            )
        )
        client_ctx = None
        if c:
            client_ctx = ssl.create_default_context(cafile=str(c["ca.pem"]))
            client_ctx.load_cert_chain(c["client.pem"], c["client.key"])
        reader, writer = await _connect_when_listening(port, client_ctx)
        est = _estimate(demo, std_deg=0.5)
        cfg = TakConfig(
            url=f"{mode}://127.0.0.1:{port}",
            stale_s=30,
            period_s=1.0,
            cert_file=str(c["client.pem"]) if c else None,
            key_file=str(c["client.key"]) if c else None,
            ca_file=str(c["ca.pem"]) if c else None,
        )
        got = Listener()
        want = {f"aoa-rescue-op7-bearing-{t.name}" for t in demo.scenario.teams} | {"aoa-rescue-op7-fix"}
        want |= {"aoa-rescue-op7-search-50-0", "aoa-rescue-op7-search-95-0"}

        def uids() -> set[str]:
            return {decode(e).cotEvent.uid for e in got.events}

        async with TakFeed(
            cfg, demo.scenario.teams, "op7", lambda: est, lambda _l, _t: None, scenario=demo.scenario
        ):
            deadline = time.monotonic() + 30
            while not want <= uids():
                assert time.monotonic() < deadline, (uids(), (tmp_path / "taky.log").read_text()[-2000:])
                with contextlib.suppress(TimeoutError):
                    got.feed(await asyncio.wait_for(reader.read(65536), 1.0))
        writer.close()
        events = {decode(e).cotEvent.uid: decode(e).cotEvent for e in got.events}
        fix = events["aoa-rescue-op7-fix"]
        assert (fix.lat, fix.lon) == pytest.approx((TARGET.lat_deg, TARGET.lon_deg), abs=2e-7)
        shape_ = events["aoa-rescue-op7-search-95-0"]
        links = [x.get("point") for x in ET.fromstring(f"<d>{shape_.detail.xmlDetail}</d>").iter("link")]
        assert len(links) > 8 and links[0] == links[-1]
    finally:
        server.terminate()
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(10)
        log.close()
