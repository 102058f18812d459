"""Opening an operation's store: move an earlier operation's aside, refuse one another live ground
station drives, or (an attached console) wait for the driving run's store and copy it."""

from __future__ import annotations

import asyncio
import contextlib
import json
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

import aiomqtt

from aoa_rescue.bus.broker import BrokerAddress, BusError
from aoa_rescue.bus.collector import check_claim
from aoa_rescue.errors import AoaRescueError
from aoa_rescue.ground.fleet import Fleet, OperationClock, decode_keys, encode_keys
from aoa_rescue.plan.scenario import Scenario
from aoa_rescue.report import report_keys_from_env
from aoa_rescue.store import Store

__all__ = ["Opened", "new_operation_id", "open_attached", "open_driven", "remember"]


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
    (``operation-<time>.db``): its pulses must not mix with this flight's; one that holds nothing (a run
    killed at its start) is deleted. An unfinished store of the same scenario is resumed, so a restarted
    console keeps its picture. Returns what was done, to log."""
    if not db_path.is_file():
        return None
    with Store(db_path) as old:
        keep = not fresh and old.meta("finished") != "1" and old.meta("scenario_toml") == scenario.source_text
        empty = old.is_empty()
    if keep:
        return f"resuming the operation in {db_path}"
    sides = [db_path.with_name(db_path.name + suffix) for suffix in ("-wal", "-shm")]
    if empty:  # a run stopped before anything was heard (killed at its start): nothing to keep
        for p in (db_path, *sides):
            p.unlink(missing_ok=True)
        return None
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(db_path.stat().st_mtime))
    target = db_path.with_name(f"operation-{stamp}.db")
    n = 1
    while target.exists():  # two operations ended within a second: never overwrite one
        n += 1
        target = db_path.with_name(f"operation-{stamp}-{n}.db")
    db_path.rename(target)
    for side in sides:
        if side.exists():
            side.rename(target.with_name(target.name + side.name[len(db_path.name) :]))
    return f"previous operation kept as {target.name}"


async def refuse_if_driven(db_path: Path, address: BrokerAddress, scenario: Scenario) -> None:
    """Resuming an operation another live ground station drives: refuse before touching its store. The
    claim must be signed by a key the store or the environment holds (a forged one is ignored)."""
    if not db_path.is_file():
        return
    with Store(db_path) as peek:
        op, kept = peek.meta("operation_id"), peek.meta("simulation_keys")
    keys = (
        decode_keys(kept) if kept else report_keys_from_env([t.name for t in scenario.teams], required=False)
    )
    if op:
        try:
            await check_claim(address, op, keys=keys)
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


ATTACH_WAIT_S = 30.0  # --attach started with (or just before) the run: how long to wait for its store


@dataclass(frozen=True)
class Opened:
    """An operation's store and what it says: its id, its start, the report keys, the operation clock,
    the links to reach the vehicles on, and what the opening did (to log)."""

    store: Store
    op: str
    started_s: float
    keys: dict[str, bytes]
    clock: OperationClock
    links: dict[str, str]
    said: str | None = None
    new: bool = False  # a new operation: its start is not yet in the store


async def open_attached(
    db_path: Path, scenario: Scenario, fleet: Fleet, stack: contextlib.ExitStack | contextlib.AsyncExitStack
) -> Opened:
    """A private copy of the driving run's store (its reports), its operation, keys, clock and links."""
    store = stack.enter_context(Store(":memory:"))
    a = await attach_copy(db_path, store, ATTACH_WAIT_S)
    if not a.op:
        raise AoaRescueError(f"--attach: {db_path} names no operation")
    keys = decode_keys(a.keys_text) if a.keys_text else fleet.report_keys(scenario, None)[0]
    clock = OperationClock.from_json(a.clock_text) if a.clock_text else OperationClock(a.started_s)
    return Opened(store, a.op, a.started_s, keys, clock, a.links)


async def open_driven(
    db_path: Path,
    scenario: Scenario,
    fleet: Fleet,
    fresh: bool,
    address: BrokerAddress,
    stack: contextlib.ExitStack | contextlib.AsyncExitStack,
) -> Opened:
    """This operation's store (a new one, or an unfinished one resumed unless ``fresh``), with its id, its
    start, the fleet's keys (kept when the fleet made them) and a fresh clock of the fleet's."""
    said = archive_previous(db_path, scenario, fresh)
    await refuse_if_driven(db_path, address, scenario)
    store = stack.enter_context(Store(db_path))
    op = store.meta("operation_id") or new_operation_id()
    kept_start = store.meta("operation_started_s")
    started = float(kept_start or time.time())
    keys, keep = fleet.report_keys(scenario, store.meta("simulation_keys"))
    if keep:  # keys made for this run: an attached console needs them
        store.set_meta("simulation_keys", encode_keys(keys))
    store.set_meta("operation_id", op)
    store.set_meta("operation_started_s", repr(started))
    clock = fleet.clock()  # a fresh clock: the fleet's vehicles start now
    store.set_meta("clock", clock.to_json())
    store.set_meta("links", json.dumps(fleet.links))
    return Opened(store, op, started, keys, clock, fleet.links, said, new=kept_start is None)
