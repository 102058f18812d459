"""Stopping asyncio tasks for certain, within a bound.

Python 3.11's ``asyncio.wait_for`` can swallow a cancellation that arrives as the awaited operation
completes (CPython gh-86296); aiomqtt waits with it on every publish, so one ``task.cancel()`` may be lost
and a plain ``await task`` then waits for ever. ``cancel_and_wait`` cancels again until the tasks end.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Iterable

__all__ = ["cancel_and_wait"]

log = logging.getLogger(__name__)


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
