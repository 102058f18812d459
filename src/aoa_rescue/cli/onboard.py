"""``aoa-rescue onboard``: the agent on a drone's companion computer."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

from rich.console import Console

from aoa_rescue.cli.common import UserError


def cmd_onboard(args: argparse.Namespace, console: Console) -> int:
    """The onboard agent of one vehicle (on its companion computer): autopilot + receiver → outbox → bus."""
    import asyncio

    from aoa_rescue.bus.broker import BrokerAddress
    from aoa_rescue.link.transport import load_signing_key, parse_endpoint
    from aoa_rescue.onboard.agent import Agent, AgentConfig
    from aoa_rescue.plan.scenario import load_scenario
    from aoa_rescue.report import report_keys_from_env

    scenario = load_scenario(args.scenario)
    team = next((t for t in scenario.teams if t.name == args.team), None)
    if team is None:
        raise UserError(
            f"--team {args.team!r}: not a team of {args.scenario} ({', '.join(t.name for t in scenario.teams)})"
        )
    vehicle = next((v for v in team.vehicles if v.name == args.vehicle), None)
    if vehicle is None:
        raise UserError(f"--vehicle {args.vehicle!r}: not a vehicle of team {team.name}")
    parse_endpoint(args.link)
    url = args.broker or scenario.bus.broker
    if not url:
        raise UserError("onboard needs a named broker (--broker mqtt://HOST:PORT or bus.broker)")
    if args.receiver.startswith("serial:"):
        try:
            ok = parse_endpoint(args.receiver[7:]).mode == "serial"
        except Exception:
            ok = False
        if not ok:
            raise UserError(f"--receiver {args.receiver}: expected serial:DEVICE:BAUD") from None
    elif args.receiver != "simulated" and not args.receiver.startswith("replay:"):
        raise UserError(
            f"--receiver must be simulated, replay:FILE or serial:DEVICE:BAUD, got {args.receiver!r}"
        )
    if args.receiver.startswith("replay:") and not Path(args.receiver[7:]).is_file():
        raise UserError(f"--receiver {args.receiver}: no such file")
    if args.receiver == "simulated" and scenario.simulation.emitter is None:
        raise UserError("--receiver simulated needs [simulation].emitter in the scenario")
    keys = report_keys_from_env([team.name], required=not scenario.bus.allow_unsigned)
    cfg = AgentConfig(
        scenario=scenario,
        team=team,
        vehicle=vehicle,
        link=args.link,
        broker=BrokerAddress.parse(url, scenario.bus.username, scenario.bus.tls_ca_file),
        data_dir=Path(args.data_dir),
        key=keys.get(team.name),
        op=args.op,
        receiver=args.receiver,
        signing_key=load_signing_key(args.signing_key),
        seed=args.seed,
    )
    console.print(
        f"onboard agent {team.name}/{vehicle.name} (sysid {vehicle.sysid}) on {args.link}, broker {url}, "
        f"receiver {args.receiver}, outbox in {args.data_dir}",
        highlight=False,
    )
    # what the agent does goes to stderr at INFO (the journal under systemd): joined, mission, stops, counts
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    asyncio.run(Agent(cfg).run())
    return 0


def add_parser(sub: Any) -> None:
    """The ``onboard`` subcommand's arguments."""
    o = sub.add_parser("onboard", help="the onboard agent of one vehicle, on its companion computer")
    o.add_argument("scenario")
    o.add_argument("--team", required=True)
    o.add_argument("--vehicle", required=True, help="its name in the team (cr, er1, …)")
    o.add_argument("--link", required=True, help="to its autopilot: /dev/ttyAMA0:921600, udpout:HOST:PORT, …")
    o.add_argument("--broker", help="mqtt://HOST[:PORT] (overrides the scenario's)")
    o.add_argument("--op", help="the operation id (default: the one the ground station claims)")
    o.add_argument(
        "--receiver", default="simulated", help="simulated (default), replay:FILE.jsonl or serial:DEVICE:BAUD"
    )
    o.add_argument("--data-dir", default="aoa-onboard", help="where the durable outbox lives")
    o.add_argument("--signing-key", help="MAVLink 2 signing key file (else $AOA_MAVLINK_KEY)")
    o.add_argument("--seed", type=int, default=0, help="the simulated receiver's noise seed")
    o.set_defaults(func=cmd_onboard)
