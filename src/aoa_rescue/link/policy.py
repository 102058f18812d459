"""The retry policy of the mission protocol and of commands, in one place (mission microservice spec)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DEFAULT_POLICY", "TransferPolicy"]


@dataclass(frozen=True)
class TransferPolicy:
    """Timeouts and retries.

    Attributes:
        timeout_s: wait for the answer to a transfer-starting message (MISSION_COUNT, REQUEST_LIST,
            CLEAR_ALL, SET_CURRENT) or a command, before resending it.
        item_timeout_s: when we receive (download), wait this long for each item before re-requesting;
            when we send (upload), resend our last item after this long without a request (or three
            measured round trips, if longer): the vehicle's own re-request (ArduPilot 1 s) comes later.
        retries: resends per step before giving up (so a step is tried ``retries`` times in all); an upload
            fails when the vehicle has been silent for ``retries × timeout_s``.
        window: items requested ahead during a download (MAVProxy uses 5), so a lost item costs one
            item timeout for the whole window instead of one per item.
        not_ready_retries, not_ready_wait_s: an ArduPilot that has just booted refuses uploads with
            MAV_MISSION_NO_SPACE for ~2.4 s; retry this many times, this far apart.
    """

    timeout_s: float = 1.5
    item_timeout_s: float = 0.25
    retries: int = 5
    window: int = 5
    not_ready_retries: int = 6
    not_ready_wait_s: float = 1.0


DEFAULT_POLICY = TransferPolicy()
