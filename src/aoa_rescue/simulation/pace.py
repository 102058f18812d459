"""How fast a simulated fleet's clock may run on this machine.

A simulation asks for work in proportion to its speed-up (pulses, positions and reports per wall second),
while the ground's link and report alarms judge wall time. A machine that cannot keep up at the
scenario's speed-up (a starved laptop, two CPU hogs on its core) would let every queue grow until
heartbeats come seconds late and the alarms are false. The pacer watches the one event loop that carries
the fleet, its agents and the ground: the median lateness of the physics tick over a second of ticks.
Behind (over ``LATE_HIGH_S``), the rate falls by ``DOWN``; well ahead (under ``LATE_LOW_S``) it climbs
back by ``UP``, never above the speed-up asked for nor below ``MIN_RATE`` (real time). Measured: the
demo (nine vehicles and agents at 10×) on a fifth of a core, two CPU hogs beside it, ran at 1.0× on
average and printed no false alarm; unpaced it printed 13 errors and ended INCOMPLETE. The flights are exact in
simulated time whatever the rate (``simulation.fleet``), so pacing changes how long a run takes, never
what it measures.
"""

from __future__ import annotations

import statistics

__all__ = ["LATE_HIGH_S", "LATE_LOW_S", "MIN_RATE", "Pacer"]

WINDOW_S = 1.0  # loop seconds of ticks judged together
LATE_HIGH_S = 0.008  # a median tick this late: the loop is behind
LATE_LOW_S = 0.002  # … this early: room to speed up again
DOWN, UP = 0.7, 1.15  # the rate's factors per window behind / ahead
MIN_RATE = 1.0  # simulated seconds per wall second, at least: real time, as the field flies (the
# ground's wall-clock bound on a flight assumes no slower)


class Pacer:
    """The clock's rate from the physics tick's lateness (module docstring); ``speedup`` is the most."""

    def __init__(self, speedup: float, min_rate: float = MIN_RATE) -> None:
        self.speedup = speedup
        self.min_rate = min(min_rate, speedup)
        self.rate = speedup
        self.lowest = speedup  # the lowest rate it has set
        self._late: list[float] = []
        self._since_s: float | None = None
        self._busy_s = 0.0  # loop seconds spent below the speed-up asked for …
        self._sim_s = 0.0  # … and the simulated seconds they gave
        self._wall_s = 0.0

    def tick(self, now_s: float, late_s: float, sim_dt_s: float, loop_dt_s: float) -> float:
        """One physics tick at loop time ``now_s`` that woke ``late_s`` late and stepped ``sim_dt_s``
        simulated seconds over ``loop_dt_s``; returns the rate for the next tick."""
        self._wall_s += loop_dt_s
        self._sim_s += sim_dt_s
        if self.rate < self.speedup:
            self._busy_s += loop_dt_s
        if self._since_s is None:
            self._since_s = now_s
        self._late.append(late_s)
        if now_s - self._since_s < WINDOW_S:
            return self.rate
        late = statistics.median(self._late)
        self._late.clear()
        self._since_s = now_s
        if late > LATE_HIGH_S:
            self.rate = max(self.rate * DOWN, self.min_rate)
            self.lowest = min(self.lowest, self.rate)
        elif late < LATE_LOW_S:
            self.rate = min(self.rate * UP, self.speedup)
        return self.rate

    @property
    def mean_rate(self) -> float:
        """Simulated seconds per loop second over the ticks so far (the speed-up if none)."""
        return self._sim_s / self._wall_s if self._wall_s > 0 else self.speedup

    def summary(self) -> str | None:
        """A line for the operator when the machine slowed the simulation, else None."""
        if self.lowest >= self.speedup:
            return None
        return (
            f"this machine could not keep the simulation at {self.speedup:g}×: it ran at {self.mean_rate:.1f}× "
            f"on average ({self.lowest:.1f}× at the slowest, {self._busy_s:.0f} s slowed); what it measured "
            "is the same, only slower"
        )
