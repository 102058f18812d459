"""``aoa-rescue command-post``: every team's operation observed across the bridge, on one map page."""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any

from rich.console import Console

from aoa_rescue.cli.common import UserError

SESSION = re.compile(r"[a-z0-9_-]{1,32}")


def cmd_command_post(args: argparse.Namespace, console: Console) -> int:
    """Find each team's operation, collect it as an observer, serve the map page; the event log on stdout."""
    import asyncio

    from aoa_rescue.bus.broker import BrokerAddress
    from aoa_rescue.plan.missions.output import prepare
    from aoa_rescue.plan.scenario import load_scenario
    from aoa_rescue.report import report_keys_from_env
    from aoa_rescue.web.server import MBTiles, WebConfig, check_listen_free, parse_listen

    if not SESSION.fullmatch(args.observe):
        raise UserError(f"--observe must be 1–32 lowercase letters, digits, '-' or '_', got {args.observe!r}")
    scenario = load_scenario(args.scenario)
    url = args.broker or scenario.bus.broker
    if not url:
        raise UserError(
            "command-post needs the command post's broker (--broker mqtt://HOST:PORT or bus.broker)"
        )
    address = BrokerAddress.parse(url, scenario.bus.username, scenario.bus.tls_ca_file)
    keys = report_keys_from_env([t.name for t in scenario.teams], required=not scenario.bus.allow_unsigned)
    host, port = parse_listen(args.listen)
    check_listen_free(host, port)
    tiles = Path(args.tiles) if args.tiles else None
    if tiles is not None:
        MBTiles(tiles).close()  # a bad archive: one line before anything starts
    web = WebConfig(host, port, tiles, None, require_token=args.require_token)
    out = Path(args.out) if args.out else Path("out") / f"{scenario.name}-command-post"
    asyncio.run(_serve(prepare(scenario), out, address, keys, args.observe, web, console))
    return 0


async def _serve(
    missions: Any, out: Path, address: Any, keys: dict[str, bytes], session: str, web: Any, console: Console
) -> None:
    """Until interrupted: the command post and its map page, each new event line printed."""
    import asyncio

    from aoa_rescue.ground.command_post import CommandPost
    from aoa_rescue.web.server import MapServer

    async with CommandPost(missions, out, address, keys, session=session) as cp, MapServer(cp, web):
        shown = 0
        while True:
            new = cp.log_.count - shown
            for e in list(cp.events)[-new:] if new else ():
                word = {"error": "error", "warning": "warning"}.get(e.level, "note")
                console.print(f"{word}: {e.text}", highlight=False)
            shown = cp.log_.count
            await asyncio.sleep(0.5)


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
    p.add_argument(
        "--listen", default="127.0.0.1:8080", help="IP:PORT of the map page (default 127.0.0.1:8080)"
    )
    p.add_argument("--tiles", help="offline raster basemap for the map page (MBTiles file)")
    p.add_argument(
        "--require-token", action="store_true", help="the map page asks for its token on loopback too"
    )
    p.set_defaults(func=cmd_command_post)
