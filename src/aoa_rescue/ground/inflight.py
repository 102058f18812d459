"""The in-flight decisions, driven by what the vehicles report: when an explorer completes a stop, say at
once if its reports (or the CR's of the same pulses) are missing, apply the termination rule and, if the
team flies on, re-plan (``replan``); when every explorer has completed its last stop, release the CR.

Each decision is a pure function of the reports held when it is made (``decisions``), recorded in the
store for ``replay``; any refusal or failure is said, and the plan flies on."""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from typing import Any

from aoa_rescue.aio import cancel_and_wait, supervised
from aoa_rescue.ground.decisions import Decision, terminate, termination_outcome
from aoa_rescue.ground.replan import Replanner
from aoa_rescue.ground.state import OperationState
from aoa_rescue.ground.vehicles import VehicleState
from aoa_rescue.link.errors import LinkError

__all__ = ["STOP_REPORT_GRACE_S", "InFlight"]

STOP_REPORT_GRACE_S = 2.0  # after an explorer completes a stop, reports of it may still be on the way
REPORTS_LATE_S = 20.0  # without evidence either way, a stop's reports are said missing this much later
REPORTS_WATCH_S = 180.0  # … and watched this long for late arrivals (the alarm is then withdrawn)
SHORT_STOP_FRACTION = 0.7  # a stop with at most this share of its hover's pulses reported is said short


class InFlight:
    """The decisions of one operation (module docstring); ``close`` cancels what is still running."""

    def __init__(self, state: OperationState) -> None:
        self.state = state
        self.replanner = Replanner(state)
        self._released: set[str] = set()  # teams whose CR's hold the ground station has ended
        self._terminated: set[str] = set()  # teams whose measuring ended on their target
        self._judged: set[tuple[str, int]] = set()  # (team, stop) after which the termination rule ran
        self._side: list[asyncio.Task[None]] = []  # one-shot actions: cancelled at exit

    def _later(self, coro: Coroutine[Any, Any, None], name: str) -> None:
        """A one-shot action, kept until it ends; a failure is an error in the event log."""
        task = asyncio.get_running_loop().create_task(coro, name=name)
        supervised(task, lambda text: self.state.events.log("error", text))
        task.add_done_callback(self._side.remove)
        self._side.append(task)

    async def close(self) -> None:
        """Cancel the actions still running (the service is ending)."""
        await cancel_and_wait(list(self._side))

    # --- what the telemetry says ---------------------------------------------------------------------

    def reached(self, v: VehicleState, seq: int) -> None:
        """A vehicle reached mission item ``seq``: an explorer's stop starts the checks and decisions."""
        self.release_if_done(v.mission.team)
        stops = v.mission.stop_seqs()
        if seq in stops and len(v.mission.stop_items) > 1:
            k = stops.index(seq)
            cr_then = self._newest_pulse(v.mission.team, self.state.cr_name(v.mission.team))
            self._later(self._heard_stop(v, k, cr_then), f"reports of {v.label} stop {k + 1}")
            self._later(self._terminate_safely(v.mission.team, k), f"decide {v.mission.team} {k + 1}")

    def _newest_pulse(self, team: str, vehicle: str) -> int:
        """The newest pulse the ground holds a report of from one vehicle (-1: none, or no collector)."""
        col = self.state.collector
        reports = () if col is None else col.reports
        return max((r.pulse for r in reports if r.team == team and r.vehicle == vehicle), default=-1)

    def mission_changed(self, v: VehicleState) -> None:
        """A vehicle's MISSION_CURRENT (it may have moved past its last stop)."""
        self.release_if_done(v.mission.team)

    async def _heard_stop(self, er: VehicleState, k: int, cr_then: int) -> None:
        """An explorer has completed stop k: say while it flies, not at the end, if the ground has no report
        of that stop from it (a sensor, agent or bus failure), or none from its CR of the same pulses.
        ``cr_then``: the CR's newest pulse held when the ground heard the stop completed.

        Only on evidence: an error once its CR's reports have gone on a whole hover past the stop's end
        (the bus delivers, this explorer does not), or its agent says it cannot measure; a warning while
        the broker is unreachable (the reports wait in the outbox). Otherwise it waits
        (``REPORTS_LATE_S``): on a loaded machine every report comes late, and the alarm would be false.
        The stop's end is the newer of the explorer's newest report and ``cr_then``: the explorer's newest
        alone is the end of its previous stop, a leg and a hover earlier, which the CR passes at once (on
        a starved CI machine an explorer's reports came 2 s behind its CR's, and the alarm was false). An
        alarm whose reports arrive after all is withdrawn (``REPORTS_WATCH_S``)."""
        await asyncio.sleep(STOP_REPORT_GRACE_S)
        col = self.state.collector
        if col is None or f"{er.mission.team}/{er.mission.vehicle}" in self.state.unmeasured:
            return  # flown without measuring, as the operator chose and was told: nothing to wait for
        s, team, vehicle = self.state, er.mission.team, er.mission.vehicle
        cfg, cr = s.team(team), s.cr_name(team)
        key = f"reports:{er.label}:{k}"
        hover_pulses = cfg.hover_s / s.scenario.simulation.pulse_period_s
        loop = asyncio.get_running_loop()
        start = loop.time()
        while True:
            mine: set[int] = set()
            newest = theirs = -1  # the explorer's newest pulse of any stop, and its CR's
            for r in col.reports:  # one pass a tick
                if r.team != team:
                    continue
                if r.vehicle == vehicle:
                    newest = max(newest, r.pulse)
                    if r.stop == k:
                        mine.add(r.pulse)
                elif r.vehicle == cr:
                    theirs = max(theirs, r.pulse)
            if mine:
                break
            if not col.connected.is_set():
                if not s.events.standing(key):
                    s.events.log(
                        "warning",
                        f"{er.label}: no reports for stop {k + 1} yet: the broker is unreachable (they "
                        "wait in its agent's outbox)",
                        key=key,
                    )
            else:
                says = col.statuses.measuring((team, vehicle))
                timed_out = loop.time() - start > REPORTS_LATE_S
                gone_on = theirs > max(newest, cr_then) + hover_pulses
                if (gone_on or says != "ok" or timed_out) and not s.events.standing(key):
                    why = f"its agent says: {says}" if says != "ok" else "its agent says it measures"
                    s.events.log(
                        "error",
                        f"{er.label}: no reports for stop {k + 1} (the whole hover; {why}): check its "
                        "receiver and the agent's log on the drone",
                        key=key,
                    )
            if loop.time() - start > REPORTS_WATCH_S:
                return
            await asyncio.sleep(0.5)
        if s.events.standing(key):
            s.events.withdraw(key, f"{len(mine)} reports of it arrived late")
        # the CR must have heard the same pulses: a DToA needs both; missing once the CR's reports have
        # gone on past them (or after REPORTS_LATE_S), not while they may still be on their way
        while True:
            cr_pulses = {r.pulse for r in col.reports if r.team == team and r.vehicle == cr}
            if mine & cr_pulses:
                break
            past = max(cr_pulses, default=-1) > max(mine) + hover_pulses
            if past or loop.time() - start > REPORTS_LATE_S:
                s.events.log(
                    "error", f"{team}/{cr}: no reports of the pulses {vehicle} heard at stop {k + 1}"
                )
                return
            await asyncio.sleep(0.5)
        await self._short_stop(er, k, hover_pulses, start, cr_then)

    async def _short_stop(
        self, er: VehicleState, k: int, hover_pulses: float, start: float, cr_then: int
    ) -> None:
        """Say a stop whose reports cover at most ``SHORT_STOP_FRACTION`` of its hover's pulses (an agent
        restarted mid-hover, a receiver gap: recorded on ArduCopter, 4 of 7): the bearing uses what came,
        with fewer pulses than planned. Judged once its CR's reports have gone a hover past the stop's
        end (the newer of its newest report and ``cr_then``, the CR's newest when the stop ended; or
        ``REPORTS_LATE_S`` after it), and withdrawn if the missing reports arrive late after all."""
        s, col = self.state, self.state.collector
        assert col is not None
        team, vehicle, cr = er.mission.team, er.mission.vehicle, s.cr_name(er.mission.team)
        loop, key = asyncio.get_running_loop(), f"short:{er.label}:{k}"

        def counts() -> tuple[set[int], int]:
            mine, theirs = set(), -1
            for r in col.reports:
                if r.team == team and r.vehicle == vehicle and r.stop == k:
                    mine.add(r.pulse)
                elif r.team == team and r.vehicle == cr:
                    theirs = max(theirs, r.pulse)
            return mine, theirs

        while True:
            mine, theirs = counts()
            if theirs > max(max(mine), cr_then) + hover_pulses or loop.time() - start > REPORTS_LATE_S:
                break
            await asyncio.sleep(0.5)
        enough = SHORT_STOP_FRACTION * hover_pulses
        if len(mine) > enough or hover_pulses < 3:
            return
        s.events.log(
            "warning",
            f"{er.label}: stop {k + 1} is short: {len(mine)} reports of the {hover_pulses:.0f} pulses its hover "
            "should hear (an agent restart or a receiver gap; the agent's log on the drone says which): the "
            "bearing uses what came",
            key=key,
        )
        while loop.time() - start < REPORTS_WATCH_S:
            await asyncio.sleep(0.5)
            mine, _ = counts()
            if len(mine) > enough:
                s.events.withdraw(key, f"{len(mine)} reports of it arrived late")
                return

    # --- termination ---------------------------------------------------------------------------------

    async def _terminate_safely(self, team: str, k: int) -> None:
        try:
            await self._terminate_if_met(team, k)
        except Exception as exc:  # a rule that cannot be applied must say so, and the plan flies on
            self.state.events.decide(
                "error", f"{team}: the termination rule failed after stop {k + 1} ({exc!r}); flying the plan"
            )

    async def _terminate_if_met(self, team: str, k: int) -> None:
        """With ``stop_at_std_deg``: once every explorer has completed stop k, end the team's measuring if
        the honest interval meets it (``fusion.termination``): every explorer to its RTL item, the CR
        released with them. Stops after k are then no longer planned (no "missing stop" warnings). It runs
        at once (the explorers fly on meanwhile) on the reports stored so far: a report still on its way
        only makes the interval wider, never the decision bolder."""
        s = self.state
        cfg = s.team(team)
        target = cfg.stop_at_std_deg
        if team in self._terminated or s.read_only or s.collector is None:
            return
        if target is None:
            await self.replanner.replan_if_due(team, k)
            return
        ers = s.explorers(team)
        if not all(v.mission.stop_seqs()[k] in v.reached for v in ers) or k + 1 >= s.planned[team]:
            return
        if (team, k) in self._judged:  # each explorer's completion of stop k asks: judged once
            return
        self._judged.add((team, k))
        reports = s.collector.reports
        verdict = await asyncio.to_thread(terminate, cfg, reports, k, target)  # off the loop: the links
        s.record(Decision("termination", team, k, len(reports), target, outcome=termination_outcome(verdict)))
        s.events.decide("info", verdict.line(team, target, k + 1))
        if not verdict.met:
            await self.replanner.replan_if_due(team, k)
            return
        self._terminated.add(team)
        s.set_planned(team, k + 1)
        for v in ers:
            rtl_seq = len(v.mission.wire_items()) - 1
            try:
                await s.client(v).set_current(v.mission.sysid, rtl_seq)
            except LinkError as exc:
                s.events.decide(
                    "error", f"{v.label}: could not end its mission ({exc}); it flies its remaining stops"
                )
                continue
            v.terminated_at = k + 1
        s.events.decide(
            "warning",
            f"{team}: measuring ended after stop {k + 1} of {len(ers[0].mission.stop_items)}: explorers returning",
        )

    # --- the team stays together in time -------------------------------------------------------------

    def release_if_done(self, team: str) -> None:
        """Once every explorer of ``team`` has completed its last stop, end the CR's hold: its measurements
        were needed until then, however long the legs took (``missions.builder``)."""
        s = self.state
        if team in self._released or s.read_only or not s.clients:
            return
        cr, ers = s.cr(team), s.explorers(team)
        if cr is None or not ers or not all(v.explorer_done() for v in ers):
            return
        self._released.add(team)
        self._later(self._release(cr), f"release {cr.label}")

    async def _release(self, cr: VehicleState) -> None:
        """MISSION_SET_CURRENT to the CR's RTL item; on failure it still returns when its hold bound ends."""
        m = cr.mission
        rtl_seq = len(m.wire_items()) - 1
        log = self.state.events.log
        try:
            await self.state.client(cr).set_current(m.sysid, rtl_seq)
        except LinkError as exc:
            log("error", f"{cr.label}: could not end its hold ({exc}); it returns when its hold bound ends")
            return
        log("info", f"{cr.label}: every explorer of {m.team} has completed its last stop; CR returning")
