"""``aoa-rescue console``: the operator console (and the map page with ``--web``)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console

from aoa_rescue.cli.common import UserError, add_web_arguments, home_lat_lon, web_config

if TYPE_CHECKING:  # imported by the command itself: ``--help`` stays fast
    from aoa_rescue.plan.scenario import LatLon, Scenario


OPERATOR_REACH_M = 50_000.0  # an operator farther than this from every team is a typo (or lon,lat)


def _near_the_scenario(operator: LatLon, scenario: Scenario, text: str) -> None:
    """``--operator`` within ``OPERATOR_REACH_M`` of a team's centre (``6.56,46.52``, the GeoJSON order,
    put the operator 5,056 km away and the console said so as a fact)."""
    from aoa_rescue.geodesy import geodetic_to_enu

    def dist_m(c: LatLon) -> float:
        e, n, _ = geodetic_to_enu(operator.lat_deg, operator.lon_deg, 0.0, c.lat_deg, c.lon_deg)
        return math.hypot(float(e), float(n))

    nearest = min((t.center for t in scenario.teams), key=dist_m)
    d = dist_m(nearest)
    if d > OPERATOR_REACH_M:
        raise UserError(
            f"--operator {text} is {d / 1000:,.0f} km from the nearest team's centre "
            f"({nearest.lat_deg:.6f}, {nearest.lon_deg:.6f}): LAT,LON swapped? (within "
            f"{OPERATOR_REACH_M / 1000:.0f} km)"
        )


def cmd_console(args: argparse.Namespace, _console: Console) -> int:
    """The operator console on a scenario (``--simulate``: fake vehicles)."""
    from aoa_rescue.console.app import ConsoleApp
    from aoa_rescue.ground.service import Ground, prepare_operation
    from aoa_rescue.link.transport import load_signing_key
    from aoa_rescue.plan.scenario import LatLon, load_scenario
    from aoa_rescue.simulation.fleet import SimulatedFleet

    scenario = load_scenario(args.scenario)
    key = load_signing_key(args.signing_key)
    out = Path(args.out or f"out/{scenario.name}")
    operator = None
    if args.operator:
        lat, lon = home_lat_lon(args.operator, "--operator")
        operator = LatLon(lat, lon)
        _near_the_scenario(operator, scenario, args.operator)

    web = web_config(args, operator)

    def ground() -> Ground:
        fleet = SimulatedFleet(scenario) if args.simulate else None
        missions = prepare_operation(scenario, out, write=not args.attach)
        return Ground(
            missions,
            out,
            fleet=fleet,
            broker=args.broker,
            attach=args.attach,
            signing_key=key,
            fly_without=frozenset(args.fly_without),
        )

    ConsoleApp(ground, operator, web).run()  # a safety refusal or broker error is shown in the event log
    return 0


def add_parser(sub: Any) -> None:
    """The ``console`` subcommand's arguments."""
    c = sub.add_parser(
        "console", help="the operator console (keys: u upload, s start, h hold, r RTL, x export)"
    )
    c.add_argument("scenario")
    c.add_argument(
        "--simulate", action="store_true", help="fake vehicles and, with no broker named, the embedded one"
    )
    c.add_argument("--broker", help="mqtt://HOST[:PORT] (overrides the scenario's)")
    c.add_argument(
        "--fly-without",
        action="append",
        default=[],
        metavar="TEAM/VEHICLE",
        help="let this vehicle fly though its onboard agent cannot measure (repeatable)",
    )
    c.add_argument(
        "--attach",
        action="store_true",
        help="watch an operation `aoa-rescue run` drives (its store, the bus, telemetry); read-only",
    )
    c.add_argument("--operator", help="LAT,LON of the operator, for distance and bearing to the fix")
    c.add_argument("--out", help="directory for missions, store and exports (default out/<scenario>)")
    c.add_argument("--signing-key", help="MAVLink 2 signing key file (else $AOA_MAVLINK_KEY, else unsigned)")
    add_web_arguments(c)
    c.set_defaults(func=cmd_console)
