"""In-flight re-planning: after a stop, design the team's remaining stops toward the estimate
(``decisions.design``, recorded for replay), check them as every plan is checked, and replace the
explorers' missions in flight; when the pulses show more noise than planned, add stops (the CR's longer
hold first). The stop being flown stays as planned, so a slow upload cannot split one stop's pulses
between two places. Any refusal or failure is said, and the old plan flies on."""

from __future__ import annotations

import asyncio
import json
import time
from dataclasses import replace

import numpy as np

from aoa_rescue.errors import SafetyViolation
from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu
from aoa_rescue.ground.decisions import Decision, Design, design, design_outcome
from aoa_rescue.ground.state import OperationState
from aoa_rescue.ground.vehicles import VehicleState
from aoa_rescue.link.commands import MissionState
from aoa_rescue.link.errors import LinkError
from aoa_rescue.plan.missions.builder import TeamMissions, center_mission, explorer_mission
from aoa_rescue.plan.missions.formats import plan_json, write_plan
from aoa_rescue.plan.missions.items import Mission, e7
from aoa_rescue.plan.missions.safety import check as check_flights
from aoa_rescue.plan.scenario import LatLon, TeamConfig

__all__ = ["MAX_STOPS", "Replanner"]

MAX_STOPS = 200  # as a scenario allows: an extension never gives a team more


def _en(m: Mission, idx: int, c: LatLon) -> tuple[float, float]:
    it = m.items[idx]
    e, n, _ = geodetic_to_enu(it.lat_deg, it.lon_deg, 0.0, c.lat_deg, c.lon_deg)
    return float(e), float(n)


class Replanner:
    """Re-plans of one operation's teams, one per team at a time (module docstring)."""

    def __init__(self, state: OperationState) -> None:
        self.state = state
        self._tried: set[tuple[str, int]] = set()  # (team, stop) after which a re-plan was tried
        self._locks: dict[str, asyncio.Lock] = {}

    async def replan_if_due(self, team: str, k: int) -> None:
        """With ``replan_after_stops``: once every explorer has completed stop k (k + 1 ≥ that many),
        re-plan the stops from k + 2 on (module docstring)."""
        s = self.state
        cfg = s.team(team)
        after = cfg.replan_after_stops
        if after is None or k + 1 < after or (team, k) in self._tried or s.collector is None:
            return
        ers = s.explorers(team)
        K = len(ers[0].mission.stop_items)
        # a re-plan of the last stop alone could land after the vehicle finished (a mission stored then
        # would not be flown, and PX4 in RTL would forget it had completed): with one stop left only an
        # extension is uploaded, which the vehicle needs then, and flies at once
        if not all(v.mission.stop_seqs()[k] in v.reached for v in ers) or k + 2 > min(K, s.planned[team]):
            return
        self._tried.add((team, k))
        lock = self._locks.setdefault(team, asyncio.Lock())
        if lock.locked():  # the previous re-plan is still uploading: one at a time, the newer data wait
            s.events.decide(
                "info", f"{team}: the re-plan after stop {k} is still being uploaded: none after stop {k + 1}"
            )
            return
        async with lock:
            await self._replan(team, k, cfg, ers, K)

    async def _replan(self, team: str, k: int, cfg: TeamConfig, ers: list[VehicleState], K: int) -> None:
        """Design (recorded for replay), check, upload; an extension first gives the CR the longer hold."""
        t0 = time.monotonic()
        s = self.state
        if s.collector is None:
            return
        c = cfg.center
        first = k + 2
        here = np.array([_en(v.mission, v.mission.stop_items[k + 1], c) for v in ers])
        planned = np.array(
            [[_en(v.mission, v.mission.stop_items[j], c) for v in ers] for j in range(first, K)]
        ).reshape(-1, len(ers), 2)
        target = cfg.stop_at_std_deg or cfg.target_std_deg
        reports = s.collector.reports
        dec = Decision(
            "replan", team, k, len(reports), target, here.tolist(), planned.tolist(), self._max_stops(cfg),
            fixed_en_m=here[None].tolist(),
        )  # fmt: skip
        # in a worker thread: the honest estimates it makes take a few hundred ms, which on the event loop
        # stalled every link (heartbeats unanswered, the upload late)
        d = await asyncio.to_thread(
            design, cfg, reports, k, here, planned, target, dec.max_stops, fixed_en_m=here[None]
        )
        dec = replace(dec, outcome=design_outcome(d))
        s.record(dec)

        def result(text: str, **more: object) -> None:
            s.record(replace(dec, outcome={**dec.outcome, "result": text, **more}))

        if d is None:
            s.events.decide("info", f"{team}: no bearing after stop {k + 1} yet: the plan flies on")
            return
        if K - first < 1 and not d.extended:
            result("last stop: no extension needed")
            return  # only the last stop is left, and it stays as planned
        stops_en, teams, problems = self._checked(cfg, ers, first, d.stops_en_m)
        design_s = time.monotonic() - t0
        if problems:
            result("refused")
            s.events.decide(
                "warning",
                f"{team}: re-plan after stop {k + 1} refused by the safety check ({problems[0]}); the plan flies on",
            )
            return
        if len(stops_en) > K - first:
            stops_en, teams = await self._extend(cfg, first, K, d, stops_en, teams)
        new = {m.label: m for m in next(t for t in teams if t.team.name == team).missions}
        outcome = await self._upload(ers, k, new)
        if outcome is not None:
            result(outcome)
            return
        for v in ers:
            v.mission = new[v.label]
        total = first + len(stops_en)
        if total > s.planned[team]:
            s.stop_range[team] = max(s.stop_range[team], total)  # the collector shares it
            s.set_planned(team, total)
        s.missions = replace(s.missions, teams=teams)
        self._record_flown(team, k, teams)
        result("uploaded", stops=total)
        s.events.decide(
            "warning",
            f"{team}: re-planned {f'stops {first + 1}–{total}' if total > first + 1 else f'stop {total}'} "
            + (  # an ambiguous bearing is not a direction to fly toward: the stops are to tell the two apart
                f"to tell {d.bearing_deg:.1f}° from its mirror (ambiguous after stop {k + 1}) "
                if d.ambiguous
                else f"toward {d.bearing_deg:.1f}° ± {d.std_deg:.1f}° "
            )
            + f"(designed in {design_s:.2f} s, uploaded and verified {time.monotonic() - t0:.1f} s after stop {k + 1})",
        )

    async def _upload(self, ers: list[VehicleState], k: int, new: dict[str, Mission]) -> str | None:
        """Every explorer's new mission, verified; None when all took it, else why not (the explorers that
        took it get their previous plan back)."""
        s = self.state
        done: list[VehicleState] = []
        for v in ers:
            # the item being flown: at least the next stop's (the MISSION_CURRENT saying so may lag the
            # MISSION_ITEM_REACHED that triggered this); PX4 continues from it, ArduPilot keeps its own
            flying = max(v.current_seq, v.mission.stop_seqs()[k + 1])
            if v.mission_state != MissionState.ACTIVE or flying > v.mission.stop_seqs()[k + 1]:
                # it has flown on (a slow link, a loaded ground): the new stops would come too late, and a
                # mission stored after it completed would not be flown at all
                s.events.decide(
                    "warning", f"{v.label}: already past stop {k + 2}: re-plan after stop {k + 1} dropped"
                )
                await self._restore(done)
                return "dropped"
            try:
                await s.client(v).upload_verified(new[v.label], current_seq=flying)
            except LinkError as exc:
                s.events.decide(
                    "error", f"{v.label}: re-planned mission not taken ({exc}); it flies its previous plan"
                )
                await self._restore(done)
                return "failed"
            done.append(v)
        return None

    def _max_stops(self, cfg: TeamConfig) -> int:
        """The most stops an extension may give the team: every stop's radius inside the geofence."""
        room = self.state.scenario.safety.geofence_radius_m - cfg.acceptance_radius_m - cfg.radius_m
        return int(min(MAX_STOPS, max(room // cfg.step_m + 1, 1)))

    def _checked(
        self, cfg: TeamConfig, ers: list[VehicleState], first: int, stops_en: np.ndarray
    ) -> tuple[np.ndarray, tuple[TeamMissions, ...], list[SafetyViolation]]:
        """The team's missions with ``stops_en`` (R, M, 2) from stop ``first`` on, under the safety check.
        Stops added beyond the plan are given up one by one while they break it (the endurance, mostly);
        the violations left are those of the plan's own stops."""
        K = len(ers[0].mission.stop_items)
        while True:
            teams = self._with_stops(cfg, ers, first, stops_en)
            problems = list(check_flights(teams, self.state.scenario.safety).violations)
            if not problems or len(stops_en) <= K - first:
                return stops_en, teams, problems
            stops_en = stops_en[:-1]

    def _with_stops(
        self, cfg: TeamConfig, ers: list[VehicleState], first: int, stops_en: np.ndarray
    ) -> tuple[TeamMissions, ...]:
        """Every team's missions, this team's explorers flying their stops before ``first`` and then
        ``stops_en``; its CR's hold bound for that many stops when they are more than planned."""
        c = cfg.center
        teams = self.state.missions.teams
        tm = next(t for t in teams if t.team.name == cfg.name)
        vcfg = {v.name: v for v in cfg.vehicles}
        new: dict[str, Mission] = {}
        for i, v in enumerate(ers):
            m = v.mission
            flown = [(m.items[j].lat_e7, m.items[j].lon_e7) for j in m.stop_items[:first]]
            lat, lon, _ = enu_to_geodetic(
                stops_en[:, i, 0], stops_en[:, i, 1], 0.0 * stops_en[:, i, 0], c.lat_deg, c.lon_deg
            )
            pts = flown + [(e7(float(a)), e7(float(o))) for a, o in zip(lat, lon, strict=True)]
            new[m.label] = explorer_mission(cfg, vcfg[m.vehicle], pts)
        total = first + len(stops_en)
        if total > len(ers[0].mission.stop_items):
            cr = center_mission(cfg, total)
            new[cr.label] = cr
        return tuple(
            replace(t, missions=tuple(new.get(m.label, m) for m in t.missions)) if t is tm else t
            for t in teams
        )

    async def _extend(
        self,
        cfg: TeamConfig,
        first: int,
        K: int,
        d: Design,
        stops_en: np.ndarray,
        teams: tuple[TeamMissions, ...],
    ) -> tuple[np.ndarray, tuple[TeamMissions, ...]]:
        """More stops than planned: the CR's longer hold first (its hold restarts, on both dialects, with
        the new bound); if it is not taken, the re-plan keeps the planned number of stops."""
        s = self.state
        team = cfg.name
        total = first + len(stops_en)
        cr = s.cr(team)
        assert cr is not None
        cr_new = next(m for t in teams if t.team.name == team for m in t.missions if m.label == cr.label)
        try:
            await s.client(cr).upload_verified(cr_new, current_seq=cr.current_seq)
        except LinkError as exc:
            s.events.decide(
                "error", f"{cr.label}: longer hold not taken ({exc}): no stops added, {K} as planned"
            )
            stops_en = stops_en[: K - first]
            return stops_en, self._with_stops(cfg, s.explorers(team), first, stops_en)
        cr.mission = cr_new
        short = (
            " (the target still out of reach: the most the limits allow)"
            if d.short or total < first + len(d.stops_en_m)
            else ""
        )
        s.events.decide(
            "warning",
            f"{team}: noise {d.sigma_hat_m * 100:.1f} cm from the pulses' scatter, {cfg.dtoa_sigma_m * 100:.1f} cm "
            f"planned: {total - K} stop{'s' if total - K > 1 else ''} added ({K} → {total}){short}",
        )
        return stops_en, teams

    async def _restore(self, updated: list[VehicleState]) -> None:
        """Put the previous missions back on the explorers that took a re-plan the team could not share."""
        for v in updated:
            if v.mission_state != MissionState.ACTIVE:  # it has finished the re-plan: nothing to put back
                self.state.events.decide(
                    "info", f"{v.label}: finished its re-planned stops: nothing restored"
                )
                continue
            try:
                await self.state.client(v).upload_verified(v.mission, current_seq=v.current_seq)
                self.state.events.decide("warning", f"{v.label}: previous plan restored")
            except LinkError as exc:
                self.state.events.decide(
                    "error",
                    f"{v.label}: previous plan NOT restored ({exc}): it flies the re-planned stops alone",
                )

    def _record_flown(self, team: str, k: int, teams: tuple[TeamMissions, ...]) -> None:
        """The missions actually flown: a .plan file per re-planned vehicle, and the stops in the store."""
        s = self.state
        tm = next(t for t in teams if t.team.name == team)
        c = tm.team.center
        fence = s.scenario.safety.geofence_radius_m
        flown = {}
        for m in tm.missions[1:]:
            write_plan(
                s.out_dir / f"{m.team}-{m.vehicle}-replan-{k + 1}.plan",
                plan_json(m, fence, c.lat_deg, c.lon_deg, tm.team.speed_m_s),
            )
            flown[m.vehicle] = [[m.items[i].lat_e7, m.items[i].lon_e7] for i in m.stop_items]
        if s.store is not None:
            s.store.set_meta(f"replan/{team}/{k + 1}", json.dumps(flown))
