"""The ground service's event log: what the console, the map page and ``run`` show, in order."""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["Event", "EventLog"]

KEPT = 500  # lines kept; ``count`` says how many were ever logged


@dataclass(frozen=True)
class Event:
    """One line of the event log."""

    t_s: float
    level: str  # "info" | "warning" | "error"
    text: str
    decision: bool = False  # a re-plan or a termination, or why one was not made


class EventLog:
    """The last ``KEPT`` events and a change hook (the front ends redraw on it)."""

    def __init__(self) -> None:
        self.events: collections.deque[Event] = collections.deque(maxlen=KEPT)
        self.count = 0  # lines logged so far
        self.on_change: Callable[[], None] | None = None

    def log(self, level: str, text: str, *, decision: bool = False) -> None:
        """Add a line (``decision``: a re-plan or termination, which ``run`` prints apart)."""
        self.events.append(Event(time.time(), level, text, decision))
        self.count += 1
        self.changed()

    def decide(self, level: str, text: str) -> None:
        """Log an in-flight decision."""
        self.log(level, text, decision=True)

    def changed(self) -> None:
        """Something the front ends show has changed."""
        if self.on_change is not None:
            self.on_change()
