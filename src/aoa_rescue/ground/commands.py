"""The operator's commands to every vehicle at once: upload and verify, wait until ready, start (only from
the planned take-off points, only with a verified upload of this plan), hold, return to launch. An
attached (read-only) console refuses each and says so."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable

import numpy as np

from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.ground.state import OperationState
from aoa_rescue.ground.vehicles import VehicleState
from aoa_rescue.link.commands import VehicleControl
from aoa_rescue.link.errors import LinkError, NotReadyError
from aoa_rescue.link.fleet import UploadOutcome, upload_with
from aoa_rescue.link.policy import TransferPolicy
from aoa_rescue.link.transport import MavEndpoint
from aoa_rescue.plan.missions.items import Mission

__all__ = ["READY_TIMEOUT_S", "Commands"]

READY_TIMEOUT_S = 90.0  # start: how long every vehicle may take to report a position estimate
AGENT_READY_TIMEOUT_S = 30.0  # start: how long every agent may take to say it can measure


def _short(label: str) -> str:
    """``team/vehicle`` of a vehicle label ``team/vehicle (sysid N)``."""
    return label.split(" ", 1)[0]


class Commands:
    """Commands over the service's links (module docstring); ``check`` raises if the service has failed."""

    def __init__(
        self,
        state: OperationState,
        links: dict[str, MavEndpoint],
        policy: TransferPolicy,
        check: Callable[[], None],
    ) -> None:
        self.state, self.links, self.policy, self.check = state, links, policy, check

    def jobs(self) -> list[tuple[Mission, str]]:
        """Every vehicle's mission as flown now, with the link it is reached on."""
        return [(v.mission, self.state.urls[v.mission.sysid]) for v in self.state.vehicles.values()]

    def _refused(self, what: str) -> bool:
        if self.state.read_only:
            self.state.events.log(
                "warning", f"{what}: this console is attached to another ground station (read-only)"
            )
        return self.state.read_only

    async def upload(self) -> list[UploadOutcome]:
        """Upload and verify every mission; log one line per vehicle."""
        if self._refused("upload"):
            return []
        far = self._beyond_reach()
        if far:  # nothing goes up: the plan is for another place than where the vehicles are
            outcomes = [UploadOutcome(m, False, 0.0, far[m.label]) if m.label in far else
                        UploadOutcome(m, False, 0.0, "not uploaded: another vehicle is not where the plan is")
                        for m, _ in self.jobs()]  # fmt: skip
        else:
            outcomes = await upload_with(self.state.clients, self.jobs())
        for o in outcomes:  # one line each, refused or not: `run` prints the errors as its reason
            self.state.vehicles[o.mission.label].uploaded = o.ok
            self.state.events.log("info" if o.ok else "error", o.line())
        return outcomes

    async def _each(self, what: str, action: Callable[[VehicleControl], Awaitable[object]]) -> bool:
        if self._refused(what):
            return False

        async def one(m: Mission, c: VehicleControl) -> bool:
            try:
                await action(c)
            except LinkError as exc:
                self.state.events.log("error", f"{m.label}: {what} failed: {exc}")
                return False
            return True

        controls = [
            (m, VehicleControl(self.links[u], m.sysid, m.autopilot, policy=self.policy))
            for m, u in self.jobs()
        ]
        results = await asyncio.gather(*(one(m, c) for m, c in controls))
        if all(results):
            self.state.events.log("info", f"{what}: all {len(results)} vehicles")
        return all(results)

    async def start(self) -> bool:
        """Arm and start every vehicle's mission together; refused unless every vehicle holds a verified
        upload of this plan (from this ground station: it cannot know what another one put there)."""
        missing = [v.label for v in self.state.vehicles.values() if not v.uploaded]
        if missing and not self.state.read_only:
            self.state.events.log(
                "error", f"start refused: no verified upload of this plan on {', '.join(missing)} (press u)"
            )
            return False
        if not await self.wait_ready() or not self._at_takeoff_points() or not await self.agents_measuring():
            return False
        return await self._each("start", lambda c: c.start_mission(READY_TIMEOUT_S))

    def agent_says(self, v: VehicleState) -> str:
        """What the vehicle's onboard agent says of its measuring ("ok", or why not): online in this
        operation, on the team's key, with the mission uploaded (an old or empty one would measure
        nothing, or the wrong stops), GNSS time, a position and a healthy receiver."""
        col = self.state.collector
        if col is None:
            return "no collector yet"
        return col.statuses.measuring((v.mission.team, v.mission.vehicle), v.mission.fingerprint)

    async def agents_measuring(self, timeout_s: float | None = None) -> bool:
        """Before arming: every vehicle's onboard agent says, in its signed status in this operation,
        that it can measure (joined, the uploaded mission downloaded, GNSS time, a position, the receiver
        healthy).
        Waits up to ``timeout_s``; then names each vehicle and its reason and refuses, except for the
        vehicles the operator named with ``--fly-without`` (said as a warning: their data will be missing)."""
        col = self.state.collector
        if col is None or self.state.read_only:
            return True  # attached: the driving ground station checked
        loop = asyncio.get_running_loop()
        deadline = loop.time() + (AGENT_READY_TIMEOUT_S if timeout_s is None else timeout_s)
        said: dict[str, str] = {}
        while True:
            why = {
                v.label: reason
                for v in self.state.vehicles.values()
                if (reason := self.agent_says(v)) != "ok"
            }
            excused = {lb: r for lb, r in why.items() if _short(lb) in self.state.fly_without}
            blocking = {lb: r for lb, r in why.items() if lb not in excused}
            if not blocking:
                self.state.unmeasured = frozenset(_short(lb) for lb in excused)
                for lb, r in excused.items():
                    self.state.events.log("warning", f"{lb}: flies without measuring ({r}): --fly-without")
                return True
            for lb, r in blocking.items():
                if said.get(lb) != r:
                    self.state.events.log("info", f"{lb}: waiting for its agent: {r}")
                    said[lb] = r
            if loop.time() > deadline:
                for lb, r in blocking.items():
                    self.state.events.log(
                        "error",
                        f"{lb}: start refused: its agent cannot measure ({r}); start the agent with this "
                        f"team's key, or fly without it: --fly-without {_short(lb)}",
                    )
                return False
            await asyncio.sleep(0.2)

    async def hold(self) -> bool:
        """Every vehicle stops and hovers where it is."""
        return await self._each("hold", lambda c: c.hold())

    async def rtl(self) -> bool:
        """Every vehicle returns to launch."""
        return await self._each("return to launch", lambda c: c.rtl())

    def takeoff_offsets_m(self) -> dict[str, float | None]:
        """Per vehicle, the horizontal distance of its reported position from its planned take-off point
        (None before a position has arrived)."""
        out: dict[str, float | None] = {}
        for v in self.state.vehicles.values():
            pos = v.readiness.position
            if pos is None or pos == (0, 0):
                out[v.label] = None
                continue
            m = v.mission
            e, n, _ = geodetic_to_enu(
                pos[0] / 1e7, pos[1] / 1e7, 0.0, m.home_lat_e7 / 1e7, m.home_lon_e7 / 1e7
            )
            out[v.label] = float(np.hypot(e, n))
        return out

    def _beyond_reach(self) -> dict[str, str]:
        """Before upload: a vehicle reporting a position farther from its planned take-off point than the
        geofence's radius cannot fly this plan (latitude and longitude swapped in the scenario, the wrong
        site): per such vehicle, the refusal naming both positions. A vehicle without a position yet is
        left to the start's own check."""
        reach = self.state.scenario.safety.geofence_radius_m
        offsets = self.takeoff_offsets_m()
        out = {}
        for v in self.state.vehicles.values():
            pos, m, d = v.readiness.position, v.mission, offsets.get(v.label)
            if pos is None or d is None or d <= reach:  # no position yet: the start's own check
                continue
            out[v.label] = (
                f"upload refused: it reports {pos[0] / 1e7:.6f}, {pos[1] / 1e7:.6f}, "
                f"{d / 1000:,.1f} km from its planned take-off point {m.home_lat_e7 / 1e7:.6f}, "
                f"{m.home_lon_e7 / 1e7:.6f} (beyond the geofence's {reach:g} m: latitude and longitude "
                "swapped in the scenario, or another site?)"
            )
        return out

    def _at_takeoff_points(self) -> bool:
        """Before arming: every vehicle within ``safety.takeoff_tolerance_m`` of its planned take-off point
        (the plan's separation and geofence assume it); a refusal gives the distance."""
        tol = self.state.scenario.safety.takeoff_tolerance_m
        off = {k: d for k, d in self.takeoff_offsets_m().items() if d is None or d > tol}
        for label, d in off.items():
            where = "no position" if d is None else f"{d:.1f} m from its planned take-off point"
            self.state.events.log(
                "error", f"{label}: start refused: {where} (tolerance {tol:g} m, safety.takeoff_tolerance_m)"
            )
        return not off

    async def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> bool:
        """Until every vehicle reports a position estimate, a 3D fix and passing pre-arm checks
        (``link.health``); logs what each one is still missing, and False after ``timeout_s``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        said: dict[str, tuple[str, ...]] = {}
        vehicles = self.state.vehicles
        while True:
            waiting = {
                v.label: tuple(v.readiness.missing()) for v in vehicles.values() if not v.readiness.ready
            }
            if not waiting:
                return True
            for label, missing in waiting.items():
                if said.get(label) != missing:
                    self.state.events.log(
                        "info", f"{label}: waiting to be ready: {'; '.join(missing)}", key=f"ready:{label}"
                    )
                    said[label] = missing
            if loop.time() > deadline:
                for label, missing in waiting.items():
                    err = NotReadyError(vehicles[label].mission.sysid, timeout_s, list(missing))
                    self.state.events.log("error", f"{label}: start refused: {err}")
                return False
            self.check()
            await asyncio.sleep(0.2)
