"""The ground station's background parts (the collector, the link watch, the loop-lag probe, a simulated
fleet's tasks): each runs as a task of its own, and one that ends fails the operation loudly, never
quietly (an operation whose collector has stopped would go on showing a picture that no longer moves)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Coroutine
from typing import Any

from aoa_rescue.aio import cancel_and_wait
from aoa_rescue.errors import AoaRescueError

__all__ = ["BackgroundParts", "OperationFailedError"]


class OperationFailedError(AoaRescueError):
    """A part of the ground station stopped (collector, link watch): the operation cannot go on unseen."""


class BackgroundParts:
    """Tasks whose end is a failure: the first one's is kept (``failure``), said in ``log`` and raised by
    :meth:`check`; :meth:`close` cancels them all and forgets their ends."""

    def __init__(self, log: Callable[[str, str], None]) -> None:
        self.log = log
        self.failure: BaseException | None = None
        self._tasks: list[asyncio.Task[None]] = []

    def spawn(self, coro: Coroutine[Any, Any, None], name: str) -> asyncio.Task[None]:
        """Run ``coro`` as a part named ``name``."""
        task = asyncio.create_task(coro, name=name)
        self.watch(task)
        return task

    def watch(self, task: asyncio.Task[None]) -> None:
        """Make a task started elsewhere (a fleet's) a part: its end fails the operation."""
        task.add_done_callback(self._ended)
        self._tasks.append(task)

    async def stop(self, task: asyncio.Task[None]) -> None:
        """End one part on purpose (the collector at the operation's end): not a failure."""
        task.remove_done_callback(self._ended)
        await cancel_and_wait([task])

    def _ended(self, task: asyncio.Task[None]) -> None:
        if task.cancelled() or self.failure is not None:
            return
        exc = task.exception()
        self.failure = exc or OperationFailedError(f"{task.get_name()} stopped")
        self.log("error", f"{task.get_name()} stopped: {self.failure}")

    def check(self) -> None:
        """Raise if a part has stopped: its own error if it is one of ours, else a named failure."""
        if self.failure is not None:
            if isinstance(self.failure, AoaRescueError):
                raise self.failure
            raise OperationFailedError(
                f"ground station failed: {type(self.failure).__name__}: {self.failure}"
            )

    async def wait_first(self, event: asyncio.Event, timeout_s: float) -> None:
        """Until ``event`` is set, a part ends or ``timeout_s`` passes (then ``check``)."""
        waiting = asyncio.create_task(event.wait())
        await asyncio.wait([waiting, *self._tasks], timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
        waiting.cancel()
        self.check()

    async def close(self) -> None:
        """Cancel every part (their ends are no failure now) and wait for them."""
        for task in self._tasks:
            task.remove_done_callback(self._ended)
        await cancel_and_wait(self._tasks)
        self._tasks.clear()
