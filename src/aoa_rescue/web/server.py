"""The map page: an aiohttp server over the same :class:`~aoa_rescue.ground.service.Ground` the console drives.

``GET /`` is the page (Leaflet, shipped in ``static/``, no CDN); ``GET /api/state`` one snapshot and
``GET /api/stream`` the same as server-sent events whenever it changes; ``POST /api/action/NAME`` runs an
operator action (``actions.ACTIONS``: those with a question need ``{"confirm": true}``, the page asks it
first); ``GET /tiles/Z/X/Y`` serves the operator's offline raster MBTiles archive.

Who may talk to it:
- bound to a loopback address, anyone on this machine; bound elsewhere, a token (printed at start, in
  the URL) is needed for every request and every live connection, compared in constant time;
- the ``Host`` header must name the address it is bound to (a DNS-rebinding page cannot reach it);
- an action needs ``Content-Type: application/json`` (a cross-site form or ``no-cors`` fetch cannot send
  one without a preflight, which gets no CORS answer) and, when the browser sends ``Origin``, our origin;
- attached read-only (``--attach``), every action is refused; over a command post
  (``ground.command_post``), every one but the next team's site (each team's ground flies its own).
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import math
import secrets
import socket
import sqlite3
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from types import TracebackType
from typing import Any

from aiohttp import web

from aoa_rescue.errors import AoaRescueError
from aoa_rescue.ground.actions import ACTIONS, perform, perform_site, question_for
from aoa_rescue.ground.command_post import CommandPost
from aoa_rescue.ground.service import Ground
from aoa_rescue.plan.scenario import LatLon, Role

__all__ = ["MAX_STREAMS", "MBTiles", "MapServer", "WebConfig", "check_listen_free", "parse_listen"]

MAX_STREAMS = 16  # live connections at once; more get 503 (a flood cannot pin the ground's loop)
STREAM_PERIOD_S = 0.5  # how often the state is compared and, when changed, sent
KEEPALIVE_S = 15.0  # an SSE comment this often keeps proxies and the browser from dropping the stream
STREAM_WRITE_S = 5.0  # a stream whose client does not take a write within this is dropped (an idle holder)
STREAM_MAX_S = 300.0  # a stream ends after this long; the page's EventSource reconnects by itself
EVENTS_SHOWN = 40
TILE_FORMATS = {"png": "image/png", "jpg": "image/jpeg", "jpeg": "image/jpeg", "webp": "image/webp"}

Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (IPv4 or ``[v6]``) → (host, port); AoaRescueError naming ``--listen`` otherwise."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    try:
        if not sep or not host:
            raise ValueError
        ipaddress.ip_address(host)
        p = int(port)
        if not 0 <= p <= 65535:
            raise ValueError
    except ValueError:
        raise AoaRescueError(f"--listen must be IP:PORT (e.g. 127.0.0.1:8080), got {text!r}") from None
    return host, p


def check_listen_free(host: str, port: int) -> None:
    """Refuse, before anything starts, a ``--listen`` address this machine cannot bind (in use, or not
    one of its own): a console running without its map page would look fine to its pilot."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as aiohttp binds: TIME_WAIT is no obstacle
        try:
            s.bind((host, port))
        except OSError as exc:
            raise AoaRescueError(
                f"--listen {host}:{port}: cannot serve the map page there ({exc.strerror})"
            ) from None


def _loopback(host: str) -> bool:
    return ipaddress.ip_address(host).is_loopback


class MBTiles:
    """A raster MBTiles archive, read-only (spec 1.3: TMS rows, ``metadata.format`` png/jpg/webp)."""

    def __init__(self, path: Path) -> None:
        if not path.is_file():
            raise AoaRescueError(f"--tiles {path}: no such file")
        try:
            self._db = sqlite3.connect(f"file:{path}?mode=ro", uri=True, check_same_thread=False)
            meta = dict(self._db.execute("SELECT name, value FROM metadata").fetchall())
            self._db.execute("SELECT 1 FROM tiles LIMIT 1").fetchall()
        except sqlite3.Error as exc:
            raise AoaRescueError(f"--tiles {path}: not an MBTiles archive ({exc})") from None
        fmt = str(meta.get("format", "png")).lower()
        if fmt not in TILE_FORMATS:
            raise AoaRescueError(
                f"--tiles {path}: tiles are {fmt!r}; the page draws raster tiles (png, jpg, webp) only"
            )
        self.content_type = TILE_FORMATS[fmt]
        self.min_zoom = int(meta.get("minzoom", 0))
        self.max_zoom = int(meta.get("maxzoom", 19))
        self.path = path

    def tile(self, z: int, x: int, y: int) -> bytes | None:
        """The tile at XYZ ``z/x/y`` (row flipped to TMS), or None."""
        row = self._db.execute(
            "SELECT tile_data FROM tiles WHERE zoom_level=? AND tile_column=? AND tile_row=?",
            (z, x, (1 << z) - 1 - y),
        ).fetchone()
        return None if row is None else bytes(row[0])

    def close(self) -> None:
        """Close the archive."""
        self._db.close()


@dataclass(frozen=True)
class WebConfig:
    """Where the page listens, the offline basemap, and the operator's position."""

    host: str = "127.0.0.1"
    port: int = 8080
    tiles: Path | None = None
    operator: LatLon | None = None
    require_token: bool = False  # also on a loopback address (a machine others log in to)


def _num(x: float | None, digits: int = 1) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, digits)


class MapServer:
    """``async with MapServer(ground, config) as page:`` serves the page until the block ends."""

    def __init__(self, ground: Ground | CommandPost, config: WebConfig) -> None:
        self.ground, self.config = ground, config
        need = config.require_token or not _loopback(config.host)
        self.token = secrets.token_urlsafe(18) if need else None
        self.tiles = MBTiles(config.tiles) if config.tiles is not None else None
        self.port = config.port
        self.busy = False
        self.refused = 0  # requests refused (token, host, origin, content type, read-only): counted
        self._streams = 0
        self._snap: tuple[float, str] | None = None  # (when, text): shared by every live connection
        self._runner: web.AppRunner | None = None
        self._static = resources.files("aoa_rescue.web") / "static"

    # --- lifetime -----------------------------------------------------------------------------------------

    async def __aenter__(self) -> MapServer:
        app = web.Application(middlewares=[self._guard], client_max_size=4096)
        app.add_routes(
            [
                web.get("/", self._index),
                web.get("/static/{path:.+}", self._file),
                web.get("/api/state", self._state),
                web.get("/api/stream", self._stream),
                web.post("/api/action/{name}", self._action),
                web.get("/tiles/{z:\\d+}/{x:\\d+}/{y:\\d+}", self._tile),
            ]
        )
        self._runner = web.AppRunner(app, access_log=None, shutdown_timeout=1.0)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.config.host, self.config.port)
        try:
            await site.start()
        except OSError as exc:
            await self._runner.cleanup()
            raise AoaRescueError(f"--listen {self.config.host}:{self.config.port}: {exc.strerror}") from None
        self.port = int(self._runner.addresses[0][1])  # the real one when asked for port 0
        self.ground.log("info", f"map page: {self.url}")
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._runner is not None:
            await self._runner.cleanup()
        if self.tiles is not None:
            self.tiles.close()

    @property
    def origin(self) -> str:
        """``http://HOST:PORT`` as a browser writes it."""
        host = f"[{self.config.host}]" if ":" in self.config.host else self.config.host
        return f"http://{host}:{self.port}"

    @property
    def url(self) -> str:
        """The page's address, with the token when one is needed."""
        return self.origin + "/" + (f"?token={self.token}" if self.token else "")

    # --- who may ask --------------------------------------------------------------------------------------

    def _refuse(self, status: int, why: str) -> web.Response:
        self.refused += 1
        return web.json_response({"error": why}, status=status)

    def _host_ok(self, request: web.Request) -> bool:
        """The Host names this server: its address (and, on loopback, ``localhost``). Bound to every
        interface (0.0.0.0, ::) the page is reached by any of the machine's names, so any Host is taken
        there, and the token, always required off loopback, is what keeps others out."""
        if ipaddress.ip_address(self.config.host).is_unspecified:
            return True
        host = request.host.rsplit(":", 1)[0].strip("[]") if request.host else ""
        allowed = {self.config.host} | (
            {"localhost", "127.0.0.1", "::1"} if _loopback(self.config.host) else set()
        )
        return host in allowed

    def _origin_ok(self, request: web.Request, origin: str) -> bool:
        """A POST's ``Origin`` is this page: the origin of the Host it was loaded from (already checked),
        as a browser that opened ``localhost`` rather than 127.0.0.1 sends it."""
        return origin in (self.origin, f"http://{request.host}")

    def _token_ok(self, request: web.Request) -> bool:
        if self.token is None:
            return True
        given = request.query.get("token", "")
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            given = auth[7:]
        return hmac.compare_digest(given.encode(), self.token.encode())

    @web.middleware
    async def _guard(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        if not self._host_ok(request):
            return self._refuse(403, f"Host {request.host!r} is not this server")
        if not self._token_ok(request):
            return self._refuse(401, "a token is needed: use the URL printed at start")
        if request.method == "POST":
            if request.content_type != "application/json":
                return self._refuse(415, "actions need Content-Type: application/json")
            origin = request.headers.get("Origin")
            if origin is not None and not self._origin_ok(request, origin):
                return self._refuse(403, f"Origin {origin!r} is not this page")
        return await handler(request)

    # --- the page -----------------------------------------------------------------------------------------

    async def _index(self, _request: web.Request) -> web.Response:
        html = (self._static / "index.html").read_text(encoding="utf-8")
        qs = f"?token={self.token}" if self.token else ""
        return web.Response(
            text=html.replace("{{QS}}", qs),
            content_type="text/html",
            headers={"Cache-Control": "no-store", "Content-Security-Policy": _CSP},
        )

    async def _file(self, request: web.Request) -> web.Response:
        parts = request.match_info["path"].split("/")
        if any(p in ("", ".", "..") for p in parts):
            return web.Response(status=404)
        f = self._static.joinpath(*parts)
        if not f.is_file():
            return web.Response(status=404)
        kind = {".js": "text/javascript", ".css": "text/css", ".png": "image/png"}.get(
            Path(parts[-1]).suffix, "application/octet-stream"
        )
        return web.Response(body=f.read_bytes(), content_type=kind)

    async def _tile(self, request: web.Request) -> web.Response:
        if self.tiles is None:
            return web.Response(status=404)
        z, x, y = (int(request.match_info[k]) for k in ("z", "x", "y"))
        if z > 30 or x >= (1 << z) or y >= (1 << z):
            return web.Response(status=404)
        data = await asyncio.to_thread(self.tiles.tile, z, x, y)
        if data is None:
            return web.Response(status=404)
        return web.Response(body=data, content_type=self.tiles.content_type)

    # --- state --------------------------------------------------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """Everything the page shows, as JSON-ready data (also what the tests compare)."""
        g = self.ground
        now = time.monotonic()
        roles = {(t.name, v.name): v.role for t, v in g.scenario.all_vehicles()}
        vehicles = []
        for v in g.vehicles.values():
            m = v.mission
            explorer = roles[(m.team, m.vehicle)] is Role.EXPLORER
            silent = v.silent_s(now)
            vehicles.append(
                {
                    "label": m.label,
                    "team": m.team,
                    "vehicle": m.vehicle,
                    "role": "explorer" if explorer else "center",
                    "link": "none" if silent is None else "lost" if silent > v.lost_after_s() else "ok",
                    "silent_s": _num(silent),
                    "mode": v.mode,
                    "armed": v.armed,
                    "landed": v.landed(),
                    "alt_m": _num(v.alt_m),
                    "battery_pct": v.battery_pct,
                    "stop": v.stop(),
                    "stops": len(m.stop_items) if explorer else 1,
                    "lat_deg": v.lat_deg,
                    "lon_deg": v.lon_deg,
                    "agent": g.agent_says(v),  # "ok" or why its agent cannot measure
                }
            )
        est = g.estimate
        c = g.scenario.teams[0].center
        read_only = g.attached
        return {
            "scenario": g.scenario.name,
            "op": g.op,
            "read_only": read_only,
            "busy": self.busy,
            "center": [c.lat_deg, c.lon_deg],
            "tiles": None
            if self.tiles is None
            else {"min_zoom": self.tiles.min_zoom, "max_zoom": self.tiles.max_zoom},
            "command_post": isinstance(g, CommandPost),
            "actions": [
                {
                    "name": a.name,
                    "label": a.label,
                    "question": question_for(g, a.name) if isinstance(g, Ground) else a.question,
                    "panel": a.panel,
                }
                for a in ACTIONS.values()
                if not read_only or (isinstance(g, CommandPost) and a.panel == "next_site")
            ],
            "next_site": None
            if (line := g.next_site.describe()) is None
            else {"text": line, "accepted": g.next_site.accepted},
            "vehicles": vehicles,
            "estimate": None if est is None else est.to_json(),
            "map": g.map_geojson(self.config.operator),
            "events": [
                {"level": e.level, "text": e.text, "withdrawn": e.withdrawn}
                for e in list(g.events)[-EVENTS_SHOWN:]
            ],
        }

    def _snapshot_text(self) -> str:
        """The snapshot as JSON, built at most once per half stream period however many pages watch."""
        now = time.monotonic()
        if self._snap is None or now - self._snap[0] >= STREAM_PERIOD_S / 2:
            self._snap = (now, _dumps(self.snapshot()))
        return self._snap[1]

    async def _state(self, _request: web.Request) -> web.Response:
        return web.Response(text=self._snapshot_text(), content_type="application/json")

    async def _stream(self, request: web.Request) -> web.StreamResponse:
        if self._streams >= MAX_STREAMS:
            return self._refuse(503, f"{MAX_STREAMS} live connections already")
        self._streams += 1
        try:
            resp = web.StreamResponse(
                headers={"Content-Type": "text/event-stream", "Cache-Control": "no-store"}
            )
            await resp.prepare(request)
            last, quiet_s, began = "", 0.0, time.monotonic()
            while time.monotonic() - began < STREAM_MAX_S:
                text = self._snapshot_text()
                if text != last:
                    await asyncio.wait_for(resp.write(f"data: {text}\n\n".encode()), STREAM_WRITE_S)
                    last, quiet_s = text, 0.0
                elif quiet_s >= KEEPALIVE_S:
                    await asyncio.wait_for(resp.write(b": keep-alive\n\n"), STREAM_WRITE_S)
                    quiet_s = 0.0
                await asyncio.sleep(STREAM_PERIOD_S)
                quiet_s += STREAM_PERIOD_S
            return resp
        except (ConnectionResetError, TimeoutError, asyncio.CancelledError):
            return web.StreamResponse()
        finally:
            self._streams -= 1

    async def _action(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        act = ACTIONS.get(name)
        if act is None:
            return self._refuse(404, f"no action {name!r}")
        g = self.ground
        if isinstance(g, CommandPost) and act.panel != "next_site":
            return self._refuse(403, "a command post: each team's ground station commands its vehicles")
        if isinstance(g, Ground) and g.attached:
            return self._refuse(403, "attached to another ground station: read-only")
        try:
            body = await request.json()
        except (ValueError, UnicodeDecodeError):
            return self._refuse(400, "the body must be a JSON object")
        if not isinstance(body, dict):
            return self._refuse(400, "the body must be a JSON object")
        question = question_for(g, name) if isinstance(g, Ground) else act.question
        if question is not None and body.get("confirm") is not True:
            return self._refuse(409, f"{act.label} needs a confirmation: {question}")
        if self.busy:
            return self._refuse(409, "another action is running")
        self.busy = True
        try:
            if isinstance(g, Ground):
                ok = await perform(g, name, self.config.operator)
            else:
                ok = await perform_site(g.next_site, name)
        except Exception as exc:  # one line to the page and the event log, never a traceback
            self.ground.log("error", f"{act.label} from the map page failed: {exc}")
            return web.json_response({"action": name, "ok": False, "error": str(exc)}, status=500)
        finally:
            self.busy = False
        self.ground.log("info", f"{act.label} from the map page: {'done' if ok else 'FAILED'}")
        return web.json_response({"action": name, "ok": ok})


def _dumps(doc: dict[str, Any]) -> str:
    """Strict JSON (a NaN would break the page's parser: it is a bug here, raised loudly)."""
    return json.dumps(doc, separators=(",", ":"), allow_nan=False)


_CSP = "default-src 'self'; img-src 'self' data:; style-src 'self' 'unsafe-inline'; connect-src 'self'"
