"""What the console shows of each team's progress, recomputed from the reports (so it survives a restart)
and cached per stop by the reports it rests on (the console asks four times a second)."""

from __future__ import annotations

from aoa_rescue.fusion.team import EstimateStatus, estimate_team, stop_data
from aoa_rescue.ground.state import OperationState

__all__ = ["TeamProgress"]


class TeamProgress:
    """σ by stop and pulses heard per stop, per team (module docstring)."""

    def __init__(self, state: OperationState) -> None:
        self.state = state
        self._sigma: dict[tuple[str, int, int, int], float | None] = {}  # (team, k, ER reports, CR paired)
        self._pulses: dict[str, tuple[int, list[int]]] = {}  # team → (reports then, pulses per stop)

    def sigma_by_stop(self, team: str) -> list[float | None]:
        """The team's σ (plane wave, degrees) from its first k stops, k = 1…K; None where those stops have
        no data yet."""
        col = self.state.collector
        if col is None:
            return []
        reports = [r for r in col.reports if r.team == team]
        cfg, K = self.state.team(team), self.state.planned[team]
        crs = [r for r in reports if r.role == "center"]
        out: list[float | None] = []
        for k in range(1, K + 1):
            ers = [r for r in reports if r.role != "center" and r.stop < k]
            pulses = {r.pulse for r in ers}
            paired = [r for r in crs if r.pulse in pulses]
            # the first k stops' σ changes only with their own reports (and the CR's of their pulses): a
            # new report elsewhere costs nothing (the honest estimate is milliseconds, the console asks 4/s)
            key = (team, k, len(ers), len(paired))
            if key not in self._sigma:
                e = estimate_team(cfg, [*paired, *ers], K)
                ok = e.status is EstimateStatus.ESTIMATE and k - 1 in e.stops_used
                self._sigma[key] = e.std_deg if ok else None
            out.append(self._sigma[key])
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
