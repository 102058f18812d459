"""``aoa-rescue command-post``: every team's operation observed across the bridge, on one console (and,
with ``--web``, one map page)."""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any

from rich.console import Console

from aoa_rescue.cli.common import UserError, add_web_arguments, web_config

SESSION = re.compile(r"[a-z0-9_-]{1,32}")


def cmd_command_post(args: argparse.Namespace, console: Console) -> int:
    """The command post's console over every team's operation, observed; with ``--web`` its map page."""
    del console
    from aoa_rescue.bus.broker import BrokerAddress
    from aoa_rescue.console.command_post import CommandPostApp
    from aoa_rescue.ground.command_post import CommandPost
    from aoa_rescue.plan.missions.output import prepare
    from aoa_rescue.plan.scenario import load_scenario
    from aoa_rescue.report import report_keys_from_env

    if not SESSION.fullmatch(args.observe):
        raise UserError(f"--observe must be 1–32 lowercase letters, digits, '-' or '_', got {args.observe!r}")
    scenario = load_scenario(args.scenario)
    url = args.broker or scenario.bus.broker
    if not url:
        raise UserError(
            "command-post needs the command post's broker (--broker mqtt://HOST:PORT or bus.broker)"
        )
    address = BrokerAddress.parse(url, scenario.bus.username, scenario.bus.tls_ca_file)
    # every team's, even when unsigned reports are allowed: a claim is told apart by its signature alone
    keys = report_keys_from_env([t.name for t in scenario.teams], required=True)
    web = web_config(args, None)
    out = Path(args.out) if args.out else Path("out") / f"{scenario.name}-command-post"
    missions = prepare(scenario)
    CommandPostApp(lambda: CommandPost(missions, out, address, keys, session=args.observe), web).run()
    return 0


def add_parser(sub: Any) -> None:
    """The ``command-post`` subcommand's arguments."""
    p = sub.add_parser(
        "command-post", help="every team's operation, observed across the bridge, on one map page"
    )
    p.add_argument("scenario", help="every team (the union of the teams' scenarios)")
    p.add_argument(
        "--broker", help="the command post's broker, mqtt://HOST[:PORT] (overrides the scenario's)"
    )
    p.add_argument(
        "--out", help="where each team operation's store goes (default out/<scenario>-command-post)"
    )
    p.add_argument(
        "--observe", default="cp", metavar="NAME", help="this command post's session name (default cp)"
    )
    add_web_arguments(p)
    p.set_defaults(func=cmd_command_post)
