"""The map page: in a real browser (Debian's headless Chromium, driven by Playwright) during a simulated
demo, and its guards (token, Host, Origin, content type, confirmations, live-connection cap) over HTTP."""

from __future__ import annotations

import asyncio
import os
import shutil
import sqlite3
import subprocess
import sys
import time
import zlib
from pathlib import Path
from typing import Any

import aiohttp
import pytest
import takproto

from aoa_rescue.errors import AoaRescueError
from aoa_rescue.ground.service import Ground, prepare_operation
from aoa_rescue.ground.tak import FIX_TYPE
from aoa_rescue.plan.scenario import LatLon, load_scenario
from aoa_rescue.simulation.fleet import SimulatedFleet
from aoa_rescue.web.server import MAX_STREAMS, MapServer, MBTiles, WebConfig, parse_listen

from .linkutil import ROOT
from .test_console import scenario_file

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# as root in a container, with nothing that reaches the internet (the machine's network is closed)
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
]

VISIBLE_JS = """(sel) => [...document.querySelectorAll(sel)].filter(e => {
  const r = e.getBoundingClientRect(), m = document.getElementById('map').getBoundingClientRect();
  return (r.width > 0 || r.height > 0) && r.right >= m.left && r.left <= m.right && r.bottom >= m.top && r.top <= m.bottom;
}).length"""

ZOOM_TO_SEARCH_AREA_JS = """() => {
  let b = null;
  features.eachLayer(g => g.eachLayer(l => {
    if (l.feature && l.feature.properties.kind === "search_area") b = b ? b.extend(l.getBounds()) : L.latLngBounds([l.getBounds()]);
  }));
  if (b === null) return null;
  map.fitBounds(b, { animate: false, maxZoom: 22 });
  return map.getZoom();
}"""


async def until_page(page: Any, js: str, arg: object = None, timeout_s: float = 60.0) -> None:
    """Poll a page expression until truthy (the page's CSP forbids Playwright's eval-based waits)."""
    deadline = time.monotonic() + timeout_s
    while not await page.evaluate(js, arg):
        assert time.monotonic() < deadline, f"page never showed: {js} ({arg})"
        await asyncio.sleep(0.2)


async def until(cond: Any, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(0.1)


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (.ci/run installs it)")
async def test_the_map_page_in_chromium_drives_the_demo_and_shows_wedges_and_the_fix(tmp_path: Path) -> None:
    from playwright.async_api import async_playwright

    path = scenario_file("demo", tmp_path)
    tak: list[bytes] = []  # a TAK listener on a local port: the coordinator's ATAK, in the test

    class Tak(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, _addr: object) -> None:
            tak.append(data)

    udp, _ = await asyncio.get_running_loop().create_datagram_endpoint(Tak, local_addr=("127.0.0.1", 0))
    port = udp.get_extra_info("sockname")[1]
    path.write_text(path.read_text() + f'\n[tak]\nurl = "udp://127.0.0.1:{port}"\nperiod_s = 2\n')
    s = load_scenario(path)
    operator = LatLon(46.5200, 6.5600)
    async with (
        Ground(prepare_operation(s, tmp_path / "out"), tmp_path / "out", fleet=SimulatedFleet(s)) as g,
        MapServer(g, WebConfig(port=0, operator=operator)) as srv,
        async_playwright() as pw,
    ):
        browser = await pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, timeout=60_000)
        try:
            page = await browser.new_page(viewport={"width": 1280, "height": 800})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            answers = iter([False, True])  # Hold is declined, Start accepted
            asked: list[str] = []

            async def dialog(d: Any) -> None:
                asked.append(d.message)
                await (d.accept() if next(answers, False) else d.dismiss())  # any later one: declined

            page.on("dialog", dialog)
            await page.goto(srv.url, timeout=30_000)
            await until_page(page, "() => Number(document.body.dataset.updates || 0) >= 1")
            # before any estimate: the plan is drawn (3 CRs, 24 stops), no wedge, no fix
            assert await page.evaluate(VISIBLE_JS, "path.aoa-stop") == 24
            assert await page.evaluate(VISIBLE_JS, "path.aoa-center") == 3
            assert await page.evaluate(VISIBLE_JS, "path.aoa-operator") == 1
            assert await page.evaluate(VISIBLE_JS, "path.aoa-wedge") == 0
            assert await page.evaluate(VISIBLE_JS, "path.aoa-grid") >= 4  # no basemap: the metric grid
            await page.click("#act-upload")
            await until(lambda: all(v.uploaded for v in g.vehicles.values()), 60)
            # each agent's state, as the page's vehicle table shows it: ok once it holds the uploaded mission
            agents_js = (
                "() => [...document.querySelectorAll('#vehicles tbody tr')].map(r => r.cells[5].textContent)"
            )
            await until_page(
                page, f"() => ({agents_js})().length === 9 && ({agents_js})().every(t => t === 'ok')"
            )
            await page.click("#act-hold")  # the dialog is dismissed: nothing is sent
            await page.click("#act-start")  # accepted: every vehicle arms and flies
            await until(lambda: len(asked) == 2)
            assert asked == ["Hold every vehicle where it is?", "Arm and launch ALL vehicles?"]
            await until(lambda: all(f.flight.armed for f in g.fleet.fakes.values()), 60)  # type: ignore[union-attr]
            deadline = time.monotonic() + 120
            while True:  # what a person would see: three team wedges, the fix marker and its ellipse
                seen = {
                    k: await page.evaluate(VISIBLE_JS, f"path.aoa-{k}") for k in ("wedge", "fix", "ellipse")
                }
                if seen["wedge"] == 3 and seen["fix"] == 1 and seen["ellipse"] == 1:
                    break
                assert time.monotonic() < deadline, seen
                await asyncio.sleep(0.3)
            assert not any("hold" in e.text.lower() and "map page" in e.text for e in g.events)
            assert any(e.text == "Start from the map page: done" for e in g.events)
            await until(g.complete, 90)
            await g.drain()
            deadline = time.monotonic() + 10
            while "m (95 %)" not in (await page.text_content("#fix") or ""):  # the next stream period
                assert time.monotonic() < deadline, await page.text_content("#fix")
                await asyncio.sleep(0.2)
            label = await page.text_content("#fix")
            assert label is not None and "±" in label and "m (95 %)" in label
            assert await page.evaluate(VISIBLE_JS, "path.aoa-flown") == 6  # the CRs go up and down only
            # every explorer's stops reached: 4 each in bravo and charlie, alpha's until its target was met
            reached = sum(
                len(set(v.reached) & set(v.mission.stop_seqs()))
                for v in g.vehicles.values()
                if v.mission.vehicle != "cr"
            )
            assert reached >= 2 * (4 + 4 + 2)
            assert await page.evaluate(VISIBLE_JS, "path.aoa-reached") == reached
            assert await page.text_content("#conn") == "live"
            # the next team's site: a suggestion with its marker, accepted from its own button
            await until_page(
                page,
                "() => document.getElementById('next-site').textContent.startsWith('next team')",
                timeout_s=15,
            )
            assert await page.evaluate(VISIBLE_JS, "path.aoa-suggested_site") == 1
            await page.click("#act-accept_site")
            await until(lambda: (tmp_path / "out" / "dispatch-teams.toml").is_file(), 15)
            await until_page(
                page,
                "() => document.getElementById('next-site').textContent.endsWith('(accepted)')",
                timeout_s=10,
            )
            # the 50 % and 95 % regions: a pixel or two at the fitted zoom, so zoom to them as a person would
            zoom = await page.evaluate(ZOOM_TO_SEARCH_AREA_JS)
            assert zoom is not None and zoom > 16, zoom
            await until_page(page, f"() => ({VISIBLE_JS})('path.aoa-search_area') >= 2", timeout_s=10)
            shot = tmp_path / "map.png"
            await page.screenshot(path=str(shot))
            assert shot.stat().st_size > 20_000
            # zoom to the fix: the map's centre comes within a few metres of it (issue 21 §8)
            await page.click("#zoom-fix")
            near = "() => { const c = map.getCenter(); return [c.lat, c.lng, map.getZoom()]; }"
            fix = g.estimate.fix if g.estimate else None  # the last, after the drain
            assert fix is not None
            lat, lon, zoom = await page.evaluate(near)
            assert abs(lat - fix.lat_deg) < 1e-4 and abs(lon - fix.lon_deg) < 1e-4 and zoom >= 17, (
                lat,
                lon,
                zoom,
            )
            states = (
                "() => [...document.querySelectorAll('#vehicles tbody tr')].map(r => r.cells[6].textContent)"
            )
            assert set(await page.evaluate(states)) <= {"armed", "landed", "on ground"}
            # the same fix reached TAK: decoded by takproto, at the ground's position, its CE the ellipse's
            await until(lambda: bool(g.estimate and g.estimate.fix), 5)
            assert g.estimate is not None and g.estimate.fix is not None
            want = g.estimate.fix

            def fix_on_tak() -> Any:
                msgs = [takproto.parse_proto(takproto.xml2proto(d.decode())) for d in tak]
                fixes = [m.cotEvent for m in msgs if m is not None and m.cotEvent.type == FIX_TYPE]
                return next((f for f in reversed(fixes) if abs(f.lat - want.lat_deg) < 2e-7), None)

            await until(lambda: fix_on_tak() is not None, 10)
            got = fix_on_tak()
            assert abs(got.lon - want.lon_deg) < 2e-7 and abs(got.ce - want.ellipse.semi_major_m) < 0.01
            if os.environ.get("AOA_SCREENSHOT"):  # `AOA_SCREENSHOT=docs/map.png pytest -k chromium` renews it
                shutil.copy(shot, os.environ["AOA_SCREENSHOT"])
            assert not errors, errors
        finally:
            await browser.close()
            udp.close()


def _png(rgb: tuple[int, int, int]) -> bytes:
    """A 256×256 one-colour PNG, by hand (zlib), for a test tile."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        c = kind + data
        return len(data).to_bytes(4, "big") + c + zlib.crc32(c).to_bytes(4, "big")

    raw = b"".join(b"\x00" + bytes(rgb) * 256 for _ in range(256))
    ihdr = (256).to_bytes(4, "big") * 2 + bytes([8, 2, 0, 0, 0])
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")
    )


def _mbtiles(path: Path, fmt: str = "png") -> None:
    db = sqlite3.connect(path)
    db.executescript(
        "CREATE TABLE metadata (name TEXT, value TEXT);"
        "CREATE TABLE tiles (zoom_level INTEGER, tile_column INTEGER, tile_row INTEGER, tile_data BLOB);"
    )
    db.executemany(
        "INSERT INTO metadata VALUES (?, ?)", [("format", fmt), ("minzoom", "2"), ("maxzoom", "3")]
    )
    db.execute("INSERT INTO tiles VALUES (2, 1, 2, ?)", (_png((10, 200, 10)),))  # TMS row 2 = XYZ row 1
    db.commit()
    db.close()


async def test_the_page_guards_its_actions_and_its_data(tmp_path: Path) -> None:
    s = load_scenario(scenario_file("single-trf", tmp_path))
    tiles = tmp_path / "base.mbtiles"
    _mbtiles(tiles)
    async with (
        Ground(prepare_operation(s, tmp_path / "out"), tmp_path / "out", fleet=SimulatedFleet(s)) as g,
        MapServer(g, WebConfig(port=0, tiles=tiles, require_token=True)) as srv,
        aiohttp.ClientSession() as http,
    ):
        base, token = srv.origin, srv.token
        assert token and srv.url == f"{base}/?token={token}"
        assert any(e.text == f"map page: {srv.url}" for e in g.events)  # printed at start
        for path in ("/", "/api/state", "/api/stream", "/static/app.js", "/tiles/2/1/1"):
            async with http.get(base + path) as r:
                assert r.status == 401, path
            async with http.get(base + path, params={"token": token + "x"}) as r:
                assert r.status == 401, path
        auth = {"token": token}
        async with http.get(base + "/", params=auth) as r:
            page = await r.text()
            assert r.status == 200 and f"/static/app.js?token={token}" in page
            assert "default-src 'self'" in r.headers["Content-Security-Policy"]
        async with http.get(base + "/static/leaflet/leaflet.js", params=auth) as r:
            assert r.status == 200 and b"Leaflet" in await r.read()  # shipped, no CDN
        async with http.get(base + "/static/../server.py", params=auth) as r:
            assert r.status == 404
        async with http.get(base + "/tiles/2/1/1", params=auth) as r:
            assert (
                r.status == 200 and r.content_type == "image/png" and (await r.read()).startswith(b"\x89PNG")
            )
        async with http.get(base + "/tiles/2/1/2", params=auth) as r:
            assert r.status == 404
        async with http.get(base + "/api/state", headers={"Authorization": f"Bearer {token}"}) as r:
            st = await r.json()
        assert st["tiles"] == {"min_zoom": 2, "max_zoom": 3} and not st["read_only"]
        kinds = {f["properties"]["kind"] for f in st["map"]["features"]}
        assert {"center", "stop", "planned", "geofence"} <= kinds
        fleet_actions = ["upload", "start", "hold", "rtl", "export"]
        assert [a["name"] for a in st["actions"]] == [*fleet_actions, "accept_site", "dismiss_site"]
        assert [a["panel"] for a in st["actions"]] == ["fleet"] * 5 + ["next_site"] * 2
        assert st["next_site"] is None  # no bearing yet: nothing suggested
        # a DNS-rebinding page (Host: evil.example) and a cross-site request (Origin) are refused
        async with http.get(base + "/api/state", params=auth, headers={"Host": "evil.example"}) as r:
            assert r.status == 403
        action = base + "/api/action/start"
        async with http.post(
            action, params=auth, data='{"confirm": true}', headers={"Content-Type": "text/plain"}
        ) as r:
            assert r.status == 415  # what a cross-site form or no-cors fetch can send
        async with http.post(
            action, params=auth, json={"confirm": True}, headers={"Origin": "http://evil.example"}
        ) as r:
            assert r.status == 403
        async with http.post(action, params=auth, json={}) as r:
            assert r.status == 409 and "Arm and launch ALL vehicles?" in (await r.json())["error"]
        async with http.post(
            action, params=auth, data=b"\xff{", headers={"Content-Type": "application/json"}
        ) as r:
            assert r.status == 400
        async with http.post(base + "/api/action/selfdestruct", params=auth, json={}) as r:
            assert r.status == 404
        assert not any(f.flight.armed for f in g.fleet.fakes.values())  # type: ignore[union-attr]
        assert srv.refused == 10 + 1 + 5
        async with http.post(
            base + "/api/action/export", params=auth, json={}, headers={"Origin": base}
        ) as r:
            assert r.status == 200 and (await r.json())["ok"] is True
        # the page opened as localhost (issue 19 §9: its buttons got 403 for their Origin)
        here = f"localhost:{srv.port}"
        async with http.post(
            base + "/api/action/export",
            params=auth,
            json={},
            headers={"Origin": f"http://{here}", "Host": here},
        ) as r:
            assert r.status == 200
        assert (tmp_path / "out" / "operation.geojson").exists() and (
            tmp_path / "out" / "operation.kml"
        ).exists()
        # a flood of live connections: MAX_STREAMS are served, the next is refused, the page still answers
        streams = [await http.get(base + "/api/stream", params=auth) for _ in range(MAX_STREAMS)]
        try:
            for r in streams:
                assert r.status == 200 and (await r.content.readline()).startswith(b"data: {")
            async with http.get(base + "/api/stream", params=auth) as r:
                assert r.status == 503
            async with http.get(base + "/api/state", params=auth) as r:
                assert r.status == 200
        finally:
            for r in streams:
                r.close()


async def test_a_vector_or_broken_tile_archive_is_refused(tmp_path: Path) -> None:
    vec = tmp_path / "vector.mbtiles"
    _mbtiles(vec, "pbf")
    with pytest.raises(AoaRescueError, match="raster tiles"):
        MBTiles(vec)
    junk = tmp_path / "junk.mbtiles"
    junk.write_text("not sqlite")
    with pytest.raises(AoaRescueError, match="not an MBTiles archive"):
        MBTiles(junk)
    assert parse_listen("127.0.0.1:0") == ("127.0.0.1", 0)
    assert parse_listen("[::1]:8080") == ("::1", 8080)
    for bad in ("localhost:8080", "127.0.0.1", "127.0.0.1:99999", ":80"):
        with pytest.raises(AoaRescueError, match="--listen"):
            parse_listen(bad)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--web", "--listen", "nowhere"], "--listen must be IP:PORT"),
        (["--tiles", "{tmp}/missing.mbtiles"], "no such file"),
        (["--tiles", "{tmp}/vector.mbtiles"], "raster tiles"),
    ],
)
def test_bad_web_flags_are_one_line_and_exit_2(tmp_path: Path, flags: list[str], says: str) -> None:
    _mbtiles(tmp_path / "vector.mbtiles", "pbf")
    args = [f.replace("{tmp}", str(tmp_path)) for f in flags]
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "aoa_rescue.cli",
            "console",
            str(ROOT / "missions" / "demo.toml"),
            "--simulate",
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2, p
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], p.stderr


def test_a_page_bound_to_every_interface_takes_any_host_but_needs_its_token() -> None:
    """Issue 19 §9: with ``--listen 0.0.0.0`` every real Host was refused (the page was unusable); there
    the token (always required off loopback) keeps others out, so any Host is taken."""
    from aiohttp.test_utils import make_mocked_request

    wild = MapServer(None, WebConfig(host="0.0.0.0", port=8080))  # type: ignore[arg-type]  # never started
    assert wild.token is not None
    assert wild._host_ok(make_mocked_request("GET", "/", headers={"Host": "192.0.2.7:8080"}))
    local = MapServer(None, WebConfig(host="127.0.0.1", port=8080))  # type: ignore[arg-type]
    assert local.token is None
    assert not local._host_ok(make_mocked_request("GET", "/", headers={"Host": "evil.example:8080"}))
    assert MapServer(None, WebConfig(require_token=True)).token is not None  # type: ignore[arg-type]


def test_a_map_page_port_in_use_refuses_to_start(capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 21 §8: with its web port in use the console ran on without its map page and exited 0; now
    it refuses to start, one line naming the address, exit 2."""
    import socket

    from aoa_rescue.cli import main

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        scenario = str(ROOT / "missions" / "single-trf.toml")
        assert main(["console", scenario, "--simulate", "--web", "--listen", f"127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--listen 127.0.0.1:{port}: cannot serve the map page there" in err[0], err
