"""The TAK feed: each team's bearing and the fix as Cursor-on-Target events, for ATAK, WinTAK and iTAK.

Events are built with pytak's CoT helpers and sent through its transports (``pytak.protocol_factory``:
UDP unicast or multicast, TCP, TLS with a client certificate):

- the fix: type ``a-u-G`` (a ground point of unknown affiliation), ``how="m-f"`` (machine, fused from the
  teams' bearings), at 7 decimals (pytak's default of 4 is 11 m). Its ``ce`` is the 95 % ellipse's
  semi-major axis: the radius of the smallest circle about the point that holds the whole ellipse, so it
  holds at least 95 %. The ellipse's axes and orientation are in the remarks.
- each bearing: an ATAK drawing line (``u-d-f``) from the team's centre through the bearing, its two
  ``<link point=…/>`` vertices, out to ``mapping.WEDGE_REACH`` × the distance to the fix; the callsign
  says bearing ± σ, the remarks the 95 % interval and the stops behind it.
- the search area for the people on foot: each outline of the 50 % and 95 % regions (``ground.regions``)
  as a closed, filled ``u-d-f`` drawing shape, its callsign the level and the area.

Every event is stale ``stale_s`` after it is sent, and unchanged ones are sent again every ``period_s``:
a device drops an estimate within ``stale_s`` once the ground stops sending it. The uids carry the
operation id, so a new operation never moves an old one's marks.
"""

from __future__ import annotations

import asyncio
import configparser
import contextlib
import datetime
import math
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from types import TracebackType
from typing import Any

import numpy as np
import pytak

from aoa_rescue.aio import cancel_and_wait, supervised
from aoa_rescue.fusion.fix import Fix
from aoa_rescue.fusion.operation import OperationEstimate
from aoa_rescue.fusion.team import EstimateStatus, TeamEstimate
from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu
from aoa_rescue.ground.mapping import DEFAULT_WEDGE_M, WEDGE_REACH
from aoa_rescue.ground.regions import search_regions
from aoa_rescue.plan.scenario import LatLon, Scenario, TakConfig, TeamConfig
from aoa_rescue.science.region import Region

__all__ = ["FIX_TYPE", "LINE_TYPE", "TakFeed", "bearing_event", "cot_events", "fix_event", "region_event"]

FIX_TYPE = "a-u-G"
LINE_TYPE = "u-d-f"
UNKNOWN = 9999999.0  # CoT's value for an unknown hae, ce or le
CONNECT_TIMEOUT_S = 10.0
RETRY_MAX_S = 30.0
SETTLE_S = 2.0  # a connection closed sooner than this counts as refused (and is retried with back-off)
LINE_ARGB = -23296  # opaque orange (0xFFFFA500) as the signed 32-bit integer ATAK's strokeColor wants
REGION_ARGB = -14505438  # opaque green 0xFF22AA22
REGION_FILL_ARGB = 0x4022AA22  # the 50 % region: green, a quarter opaque
REGION_FILL_95_ARGB = 0x1A22AA22  # the 95 % region: fainter
REGION_VERTICES = 64  # a CoT event stays well inside one UDP datagram


def _point(lat_deg: float, lon_deg: float, ce_m: float = UNKNOWN) -> ET.Element:
    point: ET.Element = pytak.cot_point(lat_deg, lon_deg, round(ce_m, 2), UNKNOWN, UNKNOWN, precision=7)
    return point


def _stamped(event: ET.Element, stale_s: float) -> ET.Element:
    """``time``, ``start`` and ``stale`` from one reading of the clock: pytak reads it once for each, so
    ``stale − time`` could come out a millisecond longer than ``stale_s``."""
    now = datetime.datetime.now(datetime.UTC)
    for name, at in (("time", now), ("start", now), ("stale", now + datetime.timedelta(seconds=stale_s))):
        event.set(name, at.strftime(pytak.W3C_XML_DATETIME))
    return event


def fix_event(fix: Fix, op: str, stale_s: float) -> ET.Element:
    """The fix as a CoT point whose ``ce`` covers the 95 % ellipse (module docstring)."""
    el = fix.ellipse
    detail = pytak.cot_detail(flow_tag=False)
    ET.SubElement(detail, "contact", callsign=f"AoA fix ±{el.semi_major_m:.0f} m")
    note = (
        f"aoa-rescue {op}: 95 % ellipse {el.semi_major_m:.1f} × {el.semi_minor_m:.1f} m, "
        f"major axis {el.major_bearing_deg:.0f}° from north; {fix.method}"
    )
    if fix.warnings:
        note += "; note: " + "; ".join(fix.warnings)  # worded as the terminal words them
    pytak.add_remarks(detail, [note])
    event: ET.Element = pytak.cot_event(
        uid=f"aoa-rescue-{op}-fix",
        stale=max(int(stale_s), 1),
        cot_type=FIX_TYPE,
        how="m-f",
        point=_point(fix.lat_deg, fix.lon_deg, el.semi_major_m),
        detail=detail,
    )
    return _stamped(event, max(int(stale_s), 1))


def bearing_event(
    t: TeamEstimate, team: TeamConfig, op: str, stale_s: float, length_m: float, candidate: int = 0
) -> ET.Element:
    """One team's bearing as an ATAK drawing line from its centre, ``length_m`` long; an ambiguous one is
    two lines (``candidate`` 1: the mirror), each labelled AMBIGUOUS."""
    c = team.center
    b = math.radians(t.bearing_deg)
    lat, lon, _ = enu_to_geodetic(length_m * math.sin(b), length_m * math.cos(b), 0.0, c.lat_deg, c.lon_deg)
    detail = pytak.cot_detail(flow_tag=False)
    for la, lo in ((c.lat_deg, c.lon_deg), (float(lat), float(lon))):
        ET.SubElement(detail, "link", point=f"{la:.7f},{lo:.7f}")
    ET.SubElement(detail, "strokeColor", value=str(LINE_ARGB))
    ET.SubElement(detail, "strokeWeight", value="3.0")
    ET.SubElement(detail, "labels_on", value="true")
    callsign = f"{t.team} bearing {t.bearing_deg:.1f}° ± {t.std_deg:.1f}°"
    if t.ambiguous and t.mirror_bearing_deg is not None:
        callsign = f"{t.team} AMBIGUOUS {t.bearing_deg:.1f}° or {t.mirror_bearing_deg:.1f}°"
    ET.SubElement(detail, "contact", callsign=callsign)
    lo95, hi95 = t.ci95_deg
    note = f"aoa-rescue {op}: 95 % interval {lo95:.1f}–{hi95:.1f}° from {len(t.stops_used)} stops"
    if t.warnings:
        note += "; note: " + "; ".join(t.warnings)  # worded as the terminal words them (AMBIGUOUS is loud)
    pytak.add_remarks(detail, [note])
    event: ET.Element = pytak.cot_event(
        uid=f"aoa-rescue-{op}-bearing-{t.team}" + ("-mirror" if candidate else ""),
        stale=max(int(stale_s), 1),
        cot_type=LINE_TYPE,
        how="m-f",
        point=_point(c.lat_deg, c.lon_deg),
        detail=detail,
    )
    return _stamped(event, max(int(stale_s), 1))


def _range_m(a: LatLon, fix: Fix | None) -> float:
    if fix is None:
        return DEFAULT_WEDGE_M
    e, n, _ = geodetic_to_enu(fix.lat_deg, fix.lon_deg, 0.0, a.lat_deg, a.lon_deg)
    return max(WEDGE_REACH * math.hypot(float(e), float(n)), 50.0)


def region_event(region: Region, ref: LatLon, op: str, stale_s: float, part: int) -> ET.Element:
    """One outline of a search-area region as an ATAK drawing shape: a closed ``u-d-f`` (the first vertex
    repeated last), green, filled, at most ``REGION_VERTICES`` vertices; the callsign says its level and
    area, as the map page does."""
    ring = region.rings[part]
    step = max(1, math.ceil(len(ring) / REGION_VERTICES))
    pts = ring[::step]
    lat, lon, _ = enu_to_geodetic(pts[:, 0], pts[:, 1], np.zeros(len(pts)), ref.lat_deg, ref.lon_deg)
    lats, lons = np.atleast_1d(lat), np.atleast_1d(lon)
    detail = pytak.cot_detail(flow_tag=False)
    for la, lo in [*zip(lats, lons, strict=True), (lats[0], lons[0])]:
        ET.SubElement(detail, "link", point=f"{float(la):.7f},{float(lo):.7f}")
    ET.SubElement(detail, "strokeColor", value=str(REGION_ARGB))
    ET.SubElement(
        detail, "fillColor", value=str(REGION_FILL_ARGB if region.level < 0.9 else REGION_FILL_95_ARGB)
    )
    ET.SubElement(detail, "strokeWeight", value="2.0")
    ET.SubElement(detail, "labels_on", value="true")
    size = f"{region.area_m2 / 1e4:.2f} ha" if region.area_m2 >= 1e4 else f"{region.area_m2:.0f} m²"
    ET.SubElement(detail, "contact", callsign=f"search area {region.level:.0%} ({size})")
    pytak.add_remarks(
        detail,
        [
            f"aoa-rescue {op}: the person is inside with probability {region.level:.0%} (from every bearing so far)"
        ],
    )
    level = round(region.level * 100)
    event: ET.Element = pytak.cot_event(
        uid=f"aoa-rescue-{op}-search-{level}-{part}",
        stale=max(int(stale_s), 1),
        cot_type=LINE_TYPE,
        how="m-f",
        point=_point(float(lats.mean()), float(lons.mean())),
        detail=detail,
    )
    return _stamped(event, max(int(stale_s), 1))


def cot_events(
    teams: tuple[TeamConfig, ...],
    estimate: OperationEstimate | None,
    op: str,
    stale_s: float,
    scenario: Scenario | None = None,
) -> list[bytes]:
    """Every event for the estimate now: one line per team with a bearing, the fix when there is one, and
    (given the scenario) the search area's regions."""
    if estimate is None:
        return []
    by_name = {t.name: t for t in teams}
    out = [
        bearing_event(c, by_name[t.team], op, stale_s, _range_m(by_name[t.team].center, estimate.fix), i)
        for t in estimate.teams
        if t.status is EstimateStatus.ESTIMATE and math.isfinite(t.std_deg)
        for i, c in enumerate(t.candidates())
    ]
    if estimate.fix is not None:
        out.append(fix_event(estimate.fix, op, stale_s))
    if scenario is not None:
        ref, regions = search_regions(scenario, estimate)
        out += [region_event(r, ref, op, stale_s, i) for r in regions for i in range(len(r.rings))]
    return [pytak.serialize_cot(e) for e in out]


class TakFeed:
    """``async with TakFeed(config, teams, op, estimate, log):`` sends the events while the block runs.

    ``estimate`` returns the current estimate; a new one is sent at once, an unchanged one every
    ``period_s``. A server that cannot be reached or drops the connection is said once in ``log`` and
    retried with a back-off (1, 2, 4 … 30 s); the operation goes on either way."""

    def __init__(
        self,
        config: TakConfig,
        teams: tuple[TeamConfig, ...],
        op: str,
        estimate: Callable[[], OperationEstimate | None],
        log: Callable[[str, str], None],
        scenario: Scenario | None = None,
    ) -> None:
        self.config, self.teams, self.op, self.estimate, self.log = config, teams, op, estimate, log
        self.scenario = scenario  # given: the search area's regions are sent too
        self.sent = 0  # events written
        self.looks = 0  # times the feed has looked at the estimate while connected
        self.failures = 0  # connection attempts or writes that failed
        self._task: asyncio.Task[None] | None = None
        self._said_down = False

    def _section(self) -> configparser.SectionProxy:
        c = self.config
        parser = configparser.ConfigParser(interpolation=None)
        # we only send: pytak's write-only UDP (its plain udp:// also binds a reader to the same port)
        values = {"COT_URL": c.url.replace("udp://", "udp+wo://", 1)}
        if c.cert_file:
            values["PYTAK_TLS_CLIENT_CERT"] = c.cert_file
        if c.key_file:
            values["PYTAK_TLS_CLIENT_KEY"] = c.key_file
        if c.ca_file:
            values["PYTAK_TLS_CLIENT_CAFILE"] = c.ca_file
        if c.interface:
            values["PYTAK_MULTICAST_LOCAL_ADDR"] = c.interface
        parser["aoa-rescue"] = values
        return parser["aoa-rescue"]

    async def __aenter__(self) -> TakFeed:
        task = asyncio.get_running_loop().create_task(self._run(), name="TAK feed")
        self._task = supervised(task, lambda text: self.log("error", f"{text}: no more CoT is sent"))
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._task is not None:
            await cancel_and_wait([self._task])

    async def _connect(self) -> tuple[Any, Any]:
        reader, writer = await asyncio.wait_for(pytak.protocol_factory(self._section()), CONNECT_TIMEOUT_S)
        return reader, writer

    @staticmethod
    async def _until_closed(reader: asyncio.StreamReader) -> None:
        """Read (and drop: TAK servers send pings and others' events) until the server closes."""
        with contextlib.suppress(OSError, ConnectionError):
            while await reader.read(65536):
                pass

    def _down(self, what: str, exc: BaseException) -> None:
        """Count a failure; say it once per outage (not once per retry)."""
        self.failures += 1
        if not self._said_down:
            self.log("warning", f"TAK {self.config.url}: {what} ({exc or type(exc).__name__}); retrying")
            self._said_down = True

    async def _run(self) -> None:
        delay_s = 1.0
        while True:
            try:
                reader, writer = await self._connect()
            except (OSError, TimeoutError, SyntaxError, ValueError) as exc:  # pytak says SyntaxError for TLS
                self._down("cannot connect", exc)
                await asyncio.sleep(delay_s)
                delay_s = min(2 * delay_s, RETRY_MAX_S)
                continue
            closed = (
                asyncio.get_running_loop().create_task(self._until_closed(reader))
                if isinstance(reader, asyncio.StreamReader)
                else None
            )
            up_s = time.monotonic()
            try:
                await self._send_loop(pytak.TXWorker(asyncio.Queue(), self._section(), writer), closed)
            except (OSError, ConnectionError) as exc:
                # closed at once: refused (TLS 1.3 servers check the client certificate after the handshake)
                refused = time.monotonic() - up_s < SETTLE_S
                self._down(
                    "closed at once (is the client certificate refused?)" if refused else "connection lost",
                    exc,
                )
                if refused:
                    await asyncio.sleep(delay_s)
                    delay_s = min(2 * delay_s, RETRY_MAX_S)
                else:
                    delay_s = 1.0
            finally:
                if closed is not None:
                    await cancel_and_wait([closed])
                close = getattr(writer, "close", None)
                if close is not None:
                    close()

    async def _send_loop(self, tx: pytak.TXWorker, closed: asyncio.Task[None] | None) -> None:
        last: OperationEstimate | None = None
        sent_at, up_s = -math.inf, time.monotonic()
        while True:
            if closed is not None and closed.done():
                raise ConnectionError("closed by the server")
            now = time.monotonic()
            if self._said_down and now - up_s >= SETTLE_S:
                self.log("info", f"TAK {self.config.url}: connected")
                self._said_down = False
            est = self.estimate()
            self.looks += 1
            if est is not None and (est is not last or now - sent_at >= self.config.period_s):
                for event in cot_events(self.teams, est, self.op, self.config.stale_s, self.scenario):
                    await tx.send_data(event)
                    self.sent += 1
                last, sent_at = est, now
            await asyncio.sleep(0.25)
