"""``aoa-rescue collect``: the collector alone, one operation's reports into a store."""

from __future__ import annotations

import argparse
import re
from typing import Any

from rich.console import Console

from aoa_rescue.cli.common import UserError

OP_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")


def cmd_collect(args: argparse.Namespace, console: Console) -> int:
    """The collector alone, as its own process: one operation's reports from a named broker into a store."""
    if args.observe is not None and not re.fullmatch(r"[a-z0-9_-]{1,32}", args.observe):
        raise UserError(f"--observe must be 1–32 lowercase letters, digits, '-' or '_', got {args.observe!r}")
    import asyncio
    import time

    from aoa_rescue.bus.broker import BrokerAddress
    from aoa_rescue.bus.collector import Collector
    from aoa_rescue.ground.opening import remember
    from aoa_rescue.plan.planning import plan_scenario
    from aoa_rescue.plan.scenario import load_scenario
    from aoa_rescue.report import report_keys_from_env
    from aoa_rescue.store import Store

    if args.op is not None and not OP_ID.fullmatch(args.op):
        raise UserError(f"--op {args.op!r}: an operation id is letters, digits, '-' and '_' (at most 64)")
    scenario = load_scenario(args.scenario)
    url = args.broker or scenario.bus.broker
    if not url:
        raise UserError("collect needs a named broker (--broker mqtt://HOST:PORT or bus.broker)")
    address = BrokerAddress.parse(url, scenario.bus.username, scenario.bus.tls_ca_file)
    keys = report_keys_from_env([t.name for t in scenario.teams], required=not scenario.bus.allow_unsigned)
    planned = {tp.team.name: tp.stops for tp in plan_scenario(scenario).teams}
    with Store(args.db) as store:
        op = store.meta("operation_id") or args.op
        if op is None:
            raise UserError(f"{args.db} names no operation: give --op")
        if args.op and op != args.op:
            raise UserError(f"{args.db} is the store of operation {op}, not {args.op}")
        started = float(store.meta("operation_started_s") or args.started_s or time.time())
        store.set_meta("operation_id", op)
        store.set_meta("operation_started_s", repr(started))
        remember(store, scenario, planned)
        col = Collector(
            scenario,
            store,
            address,
            planned,
            op=op,
            started_s=started,
            keys=keys,
            allow_unsigned=scenario.bus.allow_unsigned,
            read_only=args.observe is not None,
            observer_session=args.observe,
        )
        role = f" as observer {args.observe!r} (the team's ground drives)" if args.observe else ""
        console.print(f"collecting operation {op} from {address.url} into {args.db}{role}", highlight=False)
        asyncio.run(_collect(col, console))
    return 0


RECOVER_EVERY_S = 5.0  # how often the collector alone asks the agents for what it misses


async def _collect(col: Any, console: Console, recover_every_s: float = RECOVER_EVERY_S) -> None:
    """The collector and, beside it, what ``run`` does for it: every ``RECOVER_EVERY_S`` the agents are
    asked for the reports their statuses say they made and the store lacks, and a change in what is
    missing is said (a collector restarted after a broker lost its queues must not stay silent on gaps)."""
    import asyncio

    from aoa_rescue.aio import cancel_and_wait

    said: dict[str, int] = {}

    async def recover() -> None:
        while True:
            await asyncio.sleep(recover_every_s)
            gaps = col.gaps()
            await col.request_resend([g for g in gaps if g.missing])
            for g in gaps:
                label = f"{g.team}/{g.vehicle}"
                if said.get(label, 0) != g.missing:
                    text = (
                        f"{label}: {g.missing} of {g.announced} reports missing, asked again"
                        if g.missing
                        else f"{label}: all {g.announced} reports stored"
                    )
                    console.print(text, style="yellow" if g.missing else None, highlight=False)
                    said[label] = g.missing

    run = asyncio.create_task(col.run(), name="collector")
    helper = asyncio.create_task(recover(), name="collector recovery")
    try:
        done, _ = await asyncio.wait([run, helper], return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            task.result()  # a part that ended raises here: the process ends loudly
    finally:
        await cancel_and_wait([run, helper])


def add_parser(sub: Any) -> None:
    """The ``collect`` subcommand's arguments."""
    k = sub.add_parser("collect", help="the collector alone: one operation's reports into a store")
    k.add_argument("scenario")
    k.add_argument("--db", required=True, help="the operation's SQLite store")
    k.add_argument("--op", help="the operation id (taken from the store when it has one)")
    k.add_argument("--broker", help="mqtt://HOST[:PORT] (overrides the scenario's)")
    k.add_argument("--started-s", type=float, help="when the operation started (Unix s; default now)")
    k.add_argument(
        "--observe",
        metavar="NAME",
        help="collect without claiming the operation (a command post behind a bridge: the team's ground "
        "drives), under a persistent session of this name so the broker keeps what arrives meanwhile",
    )
    k.set_defaults(func=cmd_collect)
