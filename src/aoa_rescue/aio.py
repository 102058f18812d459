"""Stopping asyncio tasks for certain, within a bound; the one reconnect back-off.

Python 3.11's ``asyncio.wait_for`` can swallow a cancellation that arrives as the awaited operation
completes (CPython gh-86296); aiomqtt waits with it on every publish, so one ``task.cancel()`` may be lost
and a plain ``await task`` then waits for ever. ``cancel_and_wait`` cancels again until the tasks end.
"""

from __future__ import annotations

import asyncio
import logging
import random
from collections.abc import Callable, Iterable
from typing import TypeVar

__all__ = ["Backoff", "cancel_and_wait", "supervised"]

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
