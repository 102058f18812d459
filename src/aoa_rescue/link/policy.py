"""The retry policy of the mission protocol and of commands, in one place (mission microservice spec)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DEFAULT_POLICY", "TransferPolicy"]


@dataclass(frozen=True)
class TransferPolicy:
    """Timeouts and retries.

    Attributes:
        timeout_s: wait for the answer to a transfer-starting message (MISSION_COUNT, REQUEST_LIST,
            CLEAR_ALL, SET_CURRENT) or a command, before resending it; during an upload, wait this long
            for the vehicle's next request (the vehicle re-requests every item timeout on its own).
        item_timeout_s: when we receive (download), wait this long for each item before re-requesting.
        retries: resends per step before giving up (so a step is tried ``retries`` times in all).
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
