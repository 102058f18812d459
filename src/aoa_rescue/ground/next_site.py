"""The next team's site as the console and the map page suggest it, live: ``ground.dispatch`` recomputed
in a worker thread (about half a second) whenever the teams' bearings change, counting the teams of the
operation without a bearing yet as they will measure (at their predicted σ). A suggestion, not a plan:
the operator accepts it (its GeoJSON, KML, map and ``[[team]]`` fragment written beside the missions and
named in the event log) or dismisses it (hidden until the bearings change)."""

from __future__ import annotations

import asyncio
import contextlib
import math
from pathlib import Path

from aoa_rescue.aio import cancel_and_wait
from aoa_rescue.errors import AoaRescueError
from aoa_rescue.fusion.operation import OperationEstimate
from aoa_rescue.ground.dispatch import DispatchResult, suggest_next, write_dispatch
from aoa_rescue.ground.events import EventLog
from aoa_rescue.plan.scenario import Scenario

__all__ = ["REFRESH_S", "NextSite", "area_text"]

REFRESH_S = 3.0  # at most one computation this often: in flight every report moves the bearings a little

Key = tuple[tuple[str, float, float, float | None], ...]


def area_text(m2: float) -> str:
    """An area as people on foot read it: m² below a hectare, else hectares."""
    return f"{m2 / 1e4:.2f} ha" if m2 >= 1e4 else f"{m2:.0f} m²"


def _key(est: OperationEstimate) -> Key:
    """What the suggestion rests on: each team's bearing, σ and mirror (to 0.01°)."""
    return tuple(
        (t.team, round(t.bearing_deg, 2), round(t.std_deg, 2), None if t.mirror_bearing_deg is None
         else round(t.mirror_bearing_deg, 2))
        for t in est.teams if t.status.value == "estimate"
    )  # fmt: skip


class NextSite:
    """The live suggestion (module docstring); ``update`` on every new estimate, on the event loop."""

    def __init__(
        self, scenario: Scenario, out_dir: Path, log: EventLog, refresh_s: float = REFRESH_S
    ) -> None:
        self.scenario, self.out_dir, self.log, self.refresh_s = scenario, out_dir, log, refresh_s
        self._last_s = -math.inf  # when the last computation began (the loop's clock)
        self.result: DispatchResult | None = None
        self.accepted = False
        self._key: Key = ()
        self._dismissed: Key | None = None
        self._said: str | None = None  # why there is no site, said once
        self._task: asyncio.Task[None] | None = None
        self._pending: OperationEstimate | None = None

    def shown(self) -> DispatchResult | None:
        """The suggestion to show: None before a bearing, while dismissed, or when no site is left."""
        return None if self._dismissed == self._key else self.result

    def update(self, est: OperationEstimate) -> None:
        """A new estimate: recompute when its bearings changed (one computation at a time, at most every
        ``refresh_s``; the newest estimate that arrived meanwhile follows)."""
        if _key(est) == self._key:
            return
        if self._task is not None and not self._task.done():
            self._pending = est
            return
        with contextlib.suppress(RuntimeError):  # no event loop: a caller fusing outside the service
            self._task = asyncio.get_running_loop().create_task(self._compute(est))

    async def _compute(self, est: OperationEstimate) -> None:
        loop = asyncio.get_running_loop()
        wait_s = self._last_s + self.refresh_s - loop.time()
        if wait_s > 0:  # the newest estimate of the while is taken after it
            await asyncio.sleep(wait_s)
            est, self._pending = self._pending or est, None
        self._last_s = loop.time()
        key = _key(est)
        try:
            result = await asyncio.to_thread(suggest_next, self.scenario, self.scenario, est, measuring=True)
        except AoaRescueError as exc:  # the search area leaves no site: said once, not per estimate
            result = None
            if str(exc) != self._said:
                self._said = str(exc)
                self.log.log("info", f"no site for a next team: {exc}")
        self.result, self._key, self.accepted = result, key, False
        self.log.changed()
        nxt, self._pending = self._pending, None
        if nxt is not None and _key(nxt) != key:  # what arrived meanwhile: this task's successor
            self._task = loop.create_task(self._compute(nxt))

    def describe(self) -> str | None:
        """One line for the event log and the page: where, how far from the estimate, the crossing, and
        the 95 % area before and after."""
        r = self.shown()
        if r is None or not r.sites:
            return None
        s = r.sites[0]
        counted = f", once {', '.join(r.counted_measuring)} too" if r.counted_measuring else ""
        return (
            f"next team's site {s.lat_deg:.6f}, {s.lon_deg:.6f}: {s.distance_m:,.0f} m from the estimate, "
            f"crossing at {s.crossing_deg:.0f}°, 95 % area {area_text(r.now_area_m2)} now → "
            f"{area_text(s.expected_area_m2)} after it{counted} (teams like {r.like.name})"
        )

    async def accept(self) -> bool:
        """Write the suggestion's files beside the missions and say where; False without a suggestion."""
        r, line = self.shown(), self.describe()
        if r is None or line is None:
            self.log.log("warning", "accept the next team's site: no suggestion now")
            return False
        paths = await asyncio.to_thread(write_dispatch, r, self.out_dir)
        self.accepted = True
        self.log.log(
            "info",
            f"accepted: {line}; its [[team]] fragment for plan-mission is {paths[2]} (edit the links), the "
            f"map {', '.join(p.name for p in (paths[0], paths[1], *paths[3:]))}",
        )
        return True

    def dismiss(self) -> bool:
        """Hide the suggestion until the bearings change; False without one."""
        if self.shown() is None:
            self.log.log("warning", "dismiss the next team's site: no suggestion now")
            return False
        self._dismissed = self._key
        self.log.log("info", "next team's site dismissed (a new bearing suggests again)")
        return True

    async def wait_idle(self, timeout_s: float = 10.0) -> None:
        """For tests and the end of a run: until the computation in hand (and the one queued) is done."""
        async with asyncio.timeout(timeout_s):
            while self._task is not None and not self._task.done():
                await asyncio.shield(self._task)

    async def close(self) -> None:
        """Cancel a computation in hand."""
        if self._task is not None:
            await cancel_and_wait([self._task])
