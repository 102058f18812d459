"""What the ground service is handed about the vehicles it flies: the field's drones, or a simulation.

The service holds no ``if simulate``: everything that differs (the operation's clock, where the report
keys come from, whether a store may be resumed, how long a flight may take, vehicles to start and to
flush) is asked of a :class:`Fleet`. :class:`FieldFleet` is the field's answer; ``simulation.fleet``
gives the simulation's.
"""

from __future__ import annotations

import asyncio
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

from aoa_rescue.bus.broker import BrokerAddress
from aoa_rescue.report import report_keys_from_env

if TYPE_CHECKING:
    from aoa_rescue.plan.missions.output import MissionSet
    from aoa_rescue.plan.scenario import Scenario

__all__ = ["FieldFleet", "Fleet", "FleetContext", "OperationClock", "decode_keys", "encode_keys"]

FLIGHT_BOUND_FACTOR = 3.0  # a flight may take this many times its planned schedule …
FLIGHT_BOUND_MARGIN_S = 60.0  # … plus this long, before ``run`` gives up waiting for the landings


@dataclass(frozen=True)
class OperationClock:
    """The operation's time (Unix seconds): ``speedup`` × the wall clock from ``epoch_s`` (1: the wall).
    Kept in the store, so an attached console shares it."""

    epoch_s: float
    speedup: float = 1.0

    def now(self) -> float:
        """The operation's time now."""
        wall = time.time()
        return wall if self.speedup == 1.0 else self.epoch_s + (wall - self.epoch_s) * self.speedup

    def epoch_loop_s(self, loop: asyncio.AbstractEventLoop) -> float:
        """The event loop's time at ``epoch_s``."""
        return loop.time() - (time.time() - self.epoch_s)

    def to_json(self) -> str:
        """As the store keeps it."""
        return json.dumps({"epoch_s": self.epoch_s, "speedup": self.speedup})

    @classmethod
    def from_json(cls, text: str) -> OperationClock:
        """As the store keeps it."""
        d = json.loads(text)
        return cls(float(d["epoch_s"]), float(d["speedup"]))


def encode_keys(keys: dict[str, bytes]) -> str:
    """Per-team keys as a store keeps them (JSON of hex strings)."""
    return json.dumps({t: k.hex() for t, k in keys.items()})


def decode_keys(text: str) -> dict[str, bytes]:
    """Per-team keys as a store keeps them."""
    return {t: bytes.fromhex(k) for t, k in json.loads(text).items()}


@dataclass(frozen=True)
class FleetContext:
    """What a fleet needs from the service to start: the operation, the broker, the keys, the clock (loop
    time and GNSS time of its epoch), the MAVLink key, where to keep files, the operation's start."""

    op: str
    broker: BrokerAddress
    keys: dict[str, bytes]
    epoch_loop_s: float
    epoch_utc_s: float
    signing_key: bytes | None
    out_dir: Path
    started_s: float  # the operation's start (GNSS time): the agents' ToA base and pulse 0


class Fleet(Protocol):
    """The vehicles of an operation as the service sees them (module docstring).

    ``links`` maps a scenario link to the one the ground uses (empty: the scenario's); ``local``: the
    vehicles run on this machine and can reach an embedded broker; ``resumable``: an unfinished store may
    be resumed (a simulation's vehicles start again at pulse 0, so it may not); ``flight_bound_s`` is in
    the seconds of ``flight_clock_s`` (a simulation's: simulated seconds, which slow down under load)."""

    links: dict[str, str]
    local: bool
    resumable: bool
    gnss_clock: bool  # the operation keeps (and starts on) the vehicles' GNSS time (``gnsstime``)

    def clock(self) -> OperationClock: ...

    def report_keys(self, scenario: Scenario, kept: str | None) -> tuple[dict[str, bytes], bool]: ...

    def flight_bound_s(self, planned_s: float) -> float: ...

    def flight_clock_s(self) -> float: ...

    def remarks(self) -> list[str]: ...

    async def start(self, ctx: FleetContext, missions: MissionSet) -> None: ...

    async def stop(self) -> None: ...

    async def flush(self, timeout_s: float) -> None: ...

    @property
    def tasks(self) -> list[asyncio.Task[None]]: ...


class FieldFleet:
    """Real drones: reached over the scenario's links and the named broker, on the wall clock, with the
    report keys of the environment; nothing to start, nothing to flush."""

    links: dict[str, str] = {}  # noqa: RUF012 (read only)
    local = False
    resumable = True
    gnss_clock = True

    def clock(self) -> OperationClock:
        """The wall clock."""
        return OperationClock(time.time())

    def report_keys(self, scenario: Scenario, kept: str | None) -> tuple[dict[str, bytes], bool]:
        """``$AOA_REPORT_KEY_<TEAM>``, required unless the scenario allows unsigned reports; never stored."""
        del kept
        teams = [t.name for t in scenario.teams]
        return report_keys_from_env(teams, required=not scenario.bus.allow_unsigned), False

    def flight_bound_s(self, planned_s: float) -> float:
        """A generous bound on the flight: ``FLIGHT_BOUND_FACTOR`` × the planned schedule + a margin."""
        return FLIGHT_BOUND_FACTOR * planned_s + FLIGHT_BOUND_MARGIN_S

    def flight_clock_s(self) -> float:
        """The clock the flight bound is measured on: the wall's."""
        return time.monotonic()

    def remarks(self) -> list[str]:
        """Nothing to add: real drones say what they do themselves."""
        return []

    async def start(self, ctx: FleetContext, missions: MissionSet) -> None:
        """Nothing to start: the drones are switched on by their crews."""
        del ctx, missions

    async def stop(self) -> None:
        """Nothing to stop."""

    async def flush(self, timeout_s: float) -> None:
        """Nothing to wait for here: the agents' outboxes are drained over the bus (``Ground.drain``)."""
        del timeout_s

    @property
    def tasks(self) -> list[asyncio.Task[None]]:
        """No tasks of ours."""
        return []
