"""The ground service's event log: what the console, the map page and ``run`` show, in order."""

from __future__ import annotations

import collections
import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["Event", "EventLog"]

KEPT = 500  # lines kept; ``count`` says how many were ever logged


@dataclass(frozen=True)
class Event:
    """One line of the event log."""

    t_s: float
    level: str  # "info" (shown as a note) | "warning" | "error"
    text: str
    decision: bool = False  # a re-plan or a termination, or why one was not made
    key: str | None = None  # an alarm that may turn out wrong: ``EventLog.withdraw`` names it by this
    withdrawn: bool = False  # it turned out wrong, and a later line says why


class EventLog:
    """The last ``KEPT`` events and a change hook (the front ends redraw on it)."""

    def __init__(self) -> None:
        self.events: collections.deque[Event] = collections.deque(maxlen=KEPT)
        self.count = 0  # lines logged so far
        self.on_change: Callable[[], None] | None = None

    def log(self, level: str, text: str, *, decision: bool = False, key: str | None = None) -> None:
        """Add a line (``decision``: a re-plan or termination, which ``run`` prints apart; ``key``: an
        alarm that ``withdraw`` may take back)."""
        self.events.append(Event(time.time(), level, text, decision, key))
        self.count += 1
        self.changed()

    def standing(self, key: str) -> bool:
        """An alarm with this key is in the log and not withdrawn."""
        return any(e.key == key and not e.withdrawn for e in self.events)

    def withdraw(self, key: str, why: str) -> None:
        """The alarms logged with ``key`` turned out wrong (the reports came late, the vehicle is back):
        mark them withdrawn (the front ends grey them out, ``run`` leaves them out of its summary) and
        say so, with ``why``, as a note. Nothing standing: nothing to say."""
        hit = [i for i, e in enumerate(self.events) if e.key == key and not e.withdrawn]
        if not hit:
            return
        first = self.events[hit[0]].text
        for i in hit:
            self.events[i] = dataclasses.replace(self.events[i], withdrawn=True)
        self.log("info", f"withdrawn: {first}: {why}")

    def decide(self, level: str, text: str) -> None:
        """Log an in-flight decision."""
        self.log(level, text, decision=True)

    def changed(self) -> None:
        """Something the front ends show has changed."""
        if self.on_change is not None:
            self.on_change()
