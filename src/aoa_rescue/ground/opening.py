"""Opening an operation's store: move an earlier operation's aside, refuse one another live ground
station drives, or (an attached console) wait for the driving run's store and copy it."""

from __future__ import annotations

import asyncio
import json
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

import aiomqtt

from aoa_rescue.bus.broker import BrokerAddress, BusError
from aoa_rescue.bus.collector import check_claim
from aoa_rescue.errors import AoaRescueError
from aoa_rescue.plan.scenario import Scenario
from aoa_rescue.store import Store

__all__ = ["Attached", "archive_previous", "attach_copy", "new_operation_id", "refuse_if_driven", "remember"]


def new_operation_id(now_s: float | None = None) -> str:
    """``YYYYMMDD-HHMMSS-xxxxxx`` (UTC, then 24 random bits): chosen when an operation starts."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(time.time() if now_s is None else now_s))
    return f"{stamp}-{secrets.token_hex(3)}"


def remember(store: Store, scenario: Scenario, planned: dict[str, int]) -> None:
    """Keep what replay needs: the scenario file's text and the planned K per team."""
    if scenario.source_text:
        store.set_meta("scenario_toml", scenario.source_text)
        store.set_meta("scenario_name", scenario.name)
    store.set_meta("planned_stops", json.dumps(planned, sort_keys=True))


def archive_previous(db_path: Path, scenario: Scenario, fresh: bool) -> str | None:
    """A store from a finished operation, another scenario, or (``fresh``) any earlier run is moved aside
    (``operation-<time>.db``): its pulses must not mix with this flight's. An unfinished store of the
    same scenario is resumed, so a restarted console keeps its picture. Returns what was done, to log."""
    if not db_path.is_file():
        return None
    with Store(db_path) as old:
        keep = not fresh and old.meta("finished") != "1" and old.meta("scenario_toml") == scenario.source_text
    if keep:
        return f"resuming the operation in {db_path}"
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(db_path.stat().st_mtime))
    target = db_path.with_name(f"operation-{stamp}.db")
    db_path.rename(target)
    for suffix in ("-wal", "-shm"):
        side = db_path.with_name(db_path.name + suffix)
        if side.exists():
            side.rename(target.with_name(target.name + suffix))
    return f"previous operation kept as {target.name}"


async def refuse_if_driven(db_path: Path, address: BrokerAddress) -> None:
    """Resuming an operation another live ground station drives: refuse before touching its store."""
    if not db_path.is_file():
        return
    with Store(db_path) as peek:
        op = peek.meta("operation_id")
    if op:
        try:
            await check_claim(address, op)
        except aiomqtt.MqttError as exc:
            raise BusError(f"broker {address.url}: {exc}") from None


@dataclass(frozen=True)
class Attached:
    """What an attached console takes from the driving run's store."""

    op: str
    started_s: float
    keys_text: str | None  # the run's report keys, when it made them (a simulation)
    clock_text: str | None  # the run's operation clock
    links: dict[str, str]


async def attach_copy(db_path: Path, into: Store, timeout_s: float) -> Attached:
    """Wait (bounded: the run may be starting) until the run's store names its operation, then copy its
    reports into ``into`` (the run's store is read, never written)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        if db_path.is_file():
            with Store(db_path) as theirs:
                if theirs.meta("operation_id") and theirs.meta("planned_stops"):
                    break
        if loop.time() > deadline:
            raise AoaRescueError(f"--attach: no operation store at {db_path} after {timeout_s:.0f} s")
        await asyncio.sleep(0.2)
    with Store(db_path) as theirs:
        for r in theirs.reports():
            into.add_report(r)
        links = theirs.meta("links")
        return Attached(
            theirs.meta("operation_id") or "",
            float(theirs.meta("operation_started_s") or time.time()),
            theirs.meta("simulation_keys"),
            theirs.meta("clock") or theirs.meta("simulation_clock"),
            json.loads(links) if links else {},
        )
