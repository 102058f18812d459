"""``aoa-rescue collect``: the collector alone, one operation's reports into a store."""

from __future__ import annotations

import argparse
from typing import Any

from rich.console import Console

from aoa_rescue.cli.common import UserError


def cmd_collect(args: argparse.Namespace, console: Console) -> int:
    """The collector alone, as its own process: one operation's reports from a named broker into a store."""
    import asyncio
    import time

    from aoa_rescue.bus.broker import BrokerAddress
    from aoa_rescue.bus.collector import Collector
    from aoa_rescue.ground.opening import remember
    from aoa_rescue.plan.planning import plan_scenario
    from aoa_rescue.plan.scenario import load_scenario
    from aoa_rescue.report import report_keys_from_env
    from aoa_rescue.store import Store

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
        )
        console.print(f"collecting operation {op} from {address.url} into {args.db}", highlight=False)
        asyncio.run(col.run())
    return 0


def add_parser(sub: Any) -> None:
    """The ``collect`` subcommand's arguments."""
    k = sub.add_parser("collect", help="the collector alone: one operation's reports into a store")
    k.add_argument("scenario")
    k.add_argument("--db", required=True, help="the operation's SQLite store")
    k.add_argument("--op", help="the operation id (taken from the store when it has one)")
    k.add_argument("--broker", help="mqtt://HOST[:PORT] (overrides the scenario's)")
    k.add_argument("--started-s", type=float, help="when the operation started (Unix s; default now)")
    k.set_defaults(func=cmd_collect)
