"""Stopping asyncio tasks for certain, within a bound; the one reconnect back-off.

Python 3.11's ``asyncio.wait_for`` can swallow a cancellation that arrives as the awaited operation
completes (CPython gh-86296); aiomqtt waits with it on every publish, so one ``task.cancel()`` may be lost
and a plain ``await task`` then waits for ever. ``cancel_and_wait`` cancels again until the tasks end.
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import logging
import random
import time
from collections.abc import Callable, Iterable
from typing import TypeVar

__all__ = ["Backoff", "LoopLag", "cancel_and_wait", "supervised"]

log = logging.getLogger(__name__)
T = TypeVar("T")


async def cancel_and_wait(tasks: Iterable[asyncio.Task[object]], timeout_s: float = 10.0) -> None:
    """Cancel ``tasks`` (again every 0.2 s while any runs) and wait until all have ended, at most
    ``timeout_s``; a task still running then is logged and left."""
    pending = {t for t in tasks if not t.done()}
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while pending and loop.time() < deadline:
        for t in pending:
            t.cancel()
        _, pending = await asyncio.wait(pending, timeout=min(0.2, max(0.0, deadline - loop.time())))
    for t in pending:
        log.error("task %s did not stop within %.0f s", t.get_name(), timeout_s)
    for t in tasks:
        if t.done() and not t.cancelled() and t.exception() is not None:
            log.debug("task %s ended with %r", t.get_name(), t.exception())


def supervised(task: asyncio.Task[T], on_failure: Callable[[str], None] | None = None) -> asyncio.Task[T]:
    """``task``, watched: if it ends with an exception (not a cancellation), that is logged at ERROR with
    its traceback and said to ``on_failure`` (an event log), never lost with the task. Returns the task."""

    def ended(t: asyncio.Task[T]) -> None:
        if t.cancelled() or t.exception() is None:
            return
        exc = t.exception()
        log.error("task %s failed", t.get_name(), exc_info=exc)
        if on_failure is not None:
            on_failure(f"{t.get_name()} failed: {type(exc).__name__}: {exc}")

    task.add_done_callback(ended)
    return task


class Backoff:
    """Delays between reconnects: exponential from ``first_s`` up to ``max_s``, each drawn uniformly below
    its bound ("full jitter"), so nine agents that lost one broker do not hammer it in step when it comes
    back; ``reset`` after a connection that worked."""

    def __init__(self, first_s: float = 0.2, max_s: float = 2.0, rng: random.Random | None = None) -> None:
        self.first_s, self.max_s = first_s, max_s
        self._rng = rng or random.Random()
        self._n = 0

    def next_s(self) -> float:
        """The next delay, seconds (at least a tenth of ``first_s``)."""
        bound = min(self.max_s, self.first_s * 2.0**self._n)
        self._n = min(self._n + 1, 30)
        return max(self.first_s / 10.0, self._rng.uniform(0.0, bound))

    def reset(self) -> None:
        """A connection worked: the next failure starts again from ``first_s``."""
        self._n = 0

    async def wait(self) -> None:
        """Sleep for the next delay."""
        await asyncio.sleep(self.next_s())


class LoopLag:
    """How late this process's event loop runs: a probe sleeps ``probe_s`` and adds up how much later it
    woke. ``lag_since(t)`` is the lateness accumulated since monotonic time ``t``: silence the process
    could not have heard (a starved laptop, or a simulation that asks more than its core gives), which
    a link-loss alarm must not blame on the vehicle. ``run`` is the probe (a task of the service)."""

    def __init__(self, probe_s: float = 0.1, keep_s: float = 120.0) -> None:
        self.probe_s, self.keep_s = probe_s, keep_s
        self.total_s = 0.0
        self._base_s = 0.0  # the sum by the newest probe no longer kept
        self._at: collections.deque[float] = collections.deque()  # monotonic time of each probe …
        self._total: collections.deque[float] = collections.deque()  # … and the lateness summed by then

    def record(self, now_s: float, late_s: float) -> None:
        """One probe that woke ``late_s`` late at ``now_s``."""
        self.total_s += max(late_s, 0.0)
        self._at.append(now_s)
        self._total.append(self.total_s)
        while self._at and self._at[0] < now_s - self.keep_s:
            self._at.popleft()
            self._base_s = self._total.popleft()

    def lag_since(self, t_s: float) -> float:
        """Lateness accumulated by the probes that woke after ``t_s``."""
        i = bisect.bisect_right(self._at, t_s)
        return self.total_s - (self._total[i - 1] if i > 0 else self._base_s)

    async def run(self) -> None:
        """Probe until cancelled."""
        while True:
            t0 = time.monotonic()
            await asyncio.sleep(self.probe_s)
            now = time.monotonic()
            self.record(now, now - t0 - self.probe_s)
