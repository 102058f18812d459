"""What the console shows of each team's progress, recomputed from the reports (so it survives a restart)
and cached per stop by the reports it rests on (the console asks four times a second)."""

from __future__ import annotations

import time

from aoa_rescue.fusion.team import EstimateStatus, estimate_team, stop_data
from aoa_rescue.ground.state import OperationState

__all__ = ["TeamProgress"]

REFRESH_S = 2.0  # the σ of a stop in flight is recomputed at most this often


class TeamProgress:
    """σ by stop and pulses heard per stop, per team (module docstring)."""

    def __init__(self, state: OperationState) -> None:
        self.state = state
        # (team, ER reports, CR paired) → (the estimate's σ, the stops it used), and per team when the
        # last one was computed: the estimate of the stop in flight is refreshed at most every REFRESH_S
        self._est: dict[tuple[str, int, int], tuple[float | None, frozenset[int]]] = {}
        self._last: dict[tuple[str, int], tuple[float, tuple[float | None, frozenset[int]]]] = {}
        self._pulses: dict[str, tuple[int, list[int]]] = {}  # team → (reports then, pulses per stop)

    def sigma_by_stop(self, team: str) -> list[float | None]:
        """The team's honest σ (degrees) from its first k stops, k = 1…K; None where those stops have
        no data yet. The first k stops' σ changes only with their own reports (and the CR's of their
        pulses), so each is cached on those; while a stop is being flown its reports change with every
        pulse, and its σ is recomputed at most every ``REFRESH_S`` (the console asks 4 times a second,
        and an honest estimate takes up to tens of milliseconds on the loop that serves the links)."""
        col = self.state.collector
        if col is None:
            return []
        reports = [r for r in col.reports if r.team == team]
        cfg, K = self.state.team(team), self.state.planned[team]
        crs = [r for r in reports if r.role == "center"]
        now = time.monotonic()
        out: list[float | None] = []
        for k in range(1, K + 1):
            ers = [r for r in reports if r.role != "center" and r.stop < k]
            pulses = {r.pulse for r in ers}
            paired = [r for r in crs if r.pulse in pulses]
            key = (team, len(ers), len(paired))
            got = self._est.get(key)
            last = self._last.get((team, k))
            if got is None and last is not None and now - last[0] < REFRESH_S:
                got = last[1]  # the stop in flight: the σ of a moment ago
            if got is None:
                e = estimate_team(cfg, [*paired, *ers], K)
                ok = e.status is EstimateStatus.ESTIMATE
                got = self._est[key] = (e.std_deg if ok else None, frozenset(e.stops_used))
                self._last[(team, k)] = (now, got)
            out.append(got[0] if k - 1 in got[1] else None)
        return out

    def pulses_heard(self, team: str) -> list[int]:
        """Pulses heard at each stop with data so far (both the CR and an ER, the fewest over its ERs):
        what the plan's prediction counts for the stops already flown."""
        col = self.state.collector
        if col is None:
            return []
        n = len(col.reports)
        if self._pulses.get(team, (-1, []))[0] != n:
            reports = [r for r in col.reports if r.team == team]
            got = {
                d.stop: min(len(p) for p in d.pulses)
                for d in stop_data(self.state.team(team), reports)
                if d.pulses
            }
            out = []
            for k in range(self.state.planned[team]):
                if k not in got:
                    break
                out.append(got[k])
            self._pulses[team] = (n, out)
        return self._pulses[team][1]
