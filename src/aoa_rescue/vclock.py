"""An asyncio event loop on a virtual clock: when nothing is ready, time jumps to the next timer.

Real sockets still work (the selector is polled without blocking), so a test can run the ground
station and fake vehicles over loopback UDP with every timeout, retry and hover taking no wall time.
Use ``asyncio.Runner(loop_factory=VirtualTimeLoop)`` or :func:`run`.
"""

from __future__ import annotations

import asyncio
import selectors
from collections.abc import Coroutine
from typing import Any, TypeVar

__all__ = ["VirtualTimeLoop", "run"]

T = TypeVar("T")


class _JumpingSelector(selectors.DefaultSelector):
    def __init__(self) -> None:
        super().__init__()
        self.loop: VirtualTimeLoop | None = None

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        ready = super().select(0)
        if ready or timeout == 0 or self.loop is None:
            return ready
        if timeout is None:  # nothing scheduled: only I/O can wake us, so really wait (briefly, repeatedly)
            return super().select(0.05)
        # Give in-flight loopback datagrams a moment before declaring the loop idle.
        ready = super().select(0.0005)
        if not ready:
            self.loop.advance(timeout)
        return ready


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """A selector event loop whose ``time()`` is virtual and jumps forward whenever the loop is idle."""

    def __init__(self) -> None:
        sel = _JumpingSelector()
        super().__init__(selector=sel)
        sel.loop = self
        self._virtual_s = 0.0

    def time(self) -> float:
        return self._virtual_s

    def advance(self, seconds: float) -> None:
        """Move the clock forward (the loop does this itself when idle)."""
        self._virtual_s += max(seconds, 0.0)


def run(main: Coroutine[Any, Any, T]) -> T:
    """Run a coroutine to completion on a fresh virtual-time loop."""
    with asyncio.Runner(loop_factory=VirtualTimeLoop) as runner:
        return runner.run(main)
