"""Link errors that carry their data: the vehicle, the operation, the stage and the MAVLink result."""

from __future__ import annotations

import enum

from aoa_rescue.errors import AoaRescueError

__all__ = [
    "CommandError",
    "LinkError",
    "LinkTimeoutError",
    "MavMissionResult",
    "MavResult",
    "MissionAckError",
    "NotReadyError",
    "VerifyError",
    "describe",
]


class MavMissionResult(enum.IntEnum):
    """MAV_MISSION_RESULT."""

    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID = 5
    INVALID_PARAM1 = 6
    INVALID_PARAM2 = 7
    INVALID_PARAM3 = 8
    INVALID_PARAM4 = 9
    INVALID_PARAM5_X = 10
    INVALID_PARAM6_Y = 11
    INVALID_PARAM7 = 12
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15


class MavResult(enum.IntEnum):
    """MAV_RESULT of a COMMAND_ACK."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6


def describe(enum_type: type[enum.IntEnum], value: int) -> str:
    """The code's name, or ``unknown (N)`` for a code this enum does not know (never raises)."""
    try:
        return f"MAV_{'MISSION' if enum_type is MavMissionResult else 'RESULT'}_{enum_type(value).name}"
    except ValueError:
        return f"unknown result ({value})"


class LinkError(AoaRescueError):
    """Base of every link error."""


class LinkTimeoutError(LinkError):
    """No answer after every retry: names the operation, the vehicle, the stage and the retry policy."""

    def __init__(
        self, operation: str, sysid: int, stage: str, tries: int, timeout_s: float, hint: str = ""
    ) -> None:
        self.operation, self.sysid, self.stage, self.tries, self.timeout_s = (
            operation,
            sysid,
            stage,
            tries,
            timeout_s,
        )
        self.hint = hint  # what the link saw meanwhile (``MavEndpoint.signing_hint``): not a dead link
        more = f"; {hint}" if hint else ""
        super().__init__(
            f"{operation} to sysid {sysid}: {stage} timed out after {tries} × {timeout_s:g} s{more}"
        )


class MissionAckError(LinkError):
    """The vehicle ended a mission transfer with a MISSION_ACK other than ACCEPTED."""

    def __init__(self, operation: str, sysid: int, result: int, mission_type: int = 0) -> None:
        self.operation, self.sysid, self.result, self.mission_type = operation, sysid, result, mission_type
        super().__init__(f"{operation} to sysid {sysid}: refused with {describe(MavMissionResult, result)}")


class VerifyError(LinkError):
    """The mission read back differs from the one uploaded."""

    def __init__(self, sysid: int, seq: int | None, detail: str) -> None:
        self.sysid, self.seq = sysid, seq
        where = "" if seq is None else f" at seq {seq}"
        super().__init__(f"mission verify of sysid {sysid}: download differs{where}: {detail}")


class CommandError(LinkError):
    """A COMMAND_LONG answered with a COMMAND_ACK other than ACCEPTED."""

    def __init__(self, sysid: int, command: str, result: int, detail: str = "") -> None:
        self.sysid, self.command, self.result = sysid, command, result
        extra = f" ({detail})" if detail else ""
        super().__init__(f"{command} on sysid {sysid}: {describe(MavResult, result)}{extra}")


class NotReadyError(LinkError):
    """A vehicle did not become ready to arm within the bound; ``missing`` says what it still lacks."""

    def __init__(self, sysid: int, timeout_s: float, missing: list[str]) -> None:
        self.sysid, self.timeout_s, self.missing = sysid, timeout_s, list(missing)
        super().__init__(f"sysid {sysid} not ready after {timeout_s:.0f} s: {'; '.join(missing)}")
