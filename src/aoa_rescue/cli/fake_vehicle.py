"""``aoa-rescue fake-vehicle``: a simulated autopilot for QGroundControl, MAVProxy, MAVSDK or our uploader."""

from __future__ import annotations

import argparse
from typing import Any

from rich.console import Console

from aoa_rescue.cli.common import UserError, home_lat_lon


def cmd_fake_vehicle(args: argparse.Namespace, console: Console) -> int:
    """Serve one fake vehicle until interrupted."""
    import asyncio

    from aoa_rescue.link.transport import load_signing_key, parse_endpoint
    from aoa_rescue.plan.scenario import Autopilot
    from aoa_rescue.simulation.autopilot.fake import FakeVehicle, FakeVehicleConfig

    lat, lon = home_lat_lon(args.home)
    parse_endpoint(args.listen)
    if not 1 <= args.sysid <= 255:
        raise UserError(f"--sysid must be 1–255, got {args.sysid}")
    if not 0 <= args.loss < 1:
        raise UserError(f"--loss must be in [0, 1), got {args.loss}")
    if not 0 < args.speedup <= 1000:
        raise UserError(f"--speedup must be in (0, 1000], got {args.speedup}")
    cfg = FakeVehicleConfig(
        sysid=args.sysid,
        link=args.listen,
        home_lat_deg=lat,
        home_lon_deg=lon,
        autopilot=Autopilot(args.autopilot),
        speedup=args.speedup,
        loss=args.loss,
        seed=args.seed,
        signing_key=load_signing_key(args.signing_key) if args.signing_key else None,
    )
    console.print(
        f"fake vehicle sysid {cfg.sysid} ({cfg.autopilot.value}) on {cfg.link}, home {lat:.7f},{lon:.7f}, "
        f"speed-up ×{cfg.speedup:g}, loss {cfg.loss:.0%}" + (", signed" if cfg.signing_key else ""),
        highlight=False,
    )
    asyncio.run(FakeVehicle(cfg).run_forever())
    return 0


def add_parser(sub: Any) -> None:
    """The ``fake-vehicle`` subcommand's arguments."""
    v = sub.add_parser("fake-vehicle", help="a simulated autopilot speaking MAVLink over UDP")
    v.add_argument("--sysid", type=int, required=True)
    v.add_argument("--listen", required=True, help="udpin:HOST:PORT to listen on (or udpout:HOST:PORT)")
    v.add_argument("--home", required=True, help="LAT,LON of the take-off point, degrees")
    v.add_argument("--autopilot", choices=["ardupilot", "px4"], default="ardupilot")
    v.add_argument("--speedup", type=float, default=1.0, help="fly this many times faster than real time")
    v.add_argument("--loss", type=float, default=0.0, help="drop this fraction of datagrams each way")
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--signing-key", help="MAVLink 2 signing key file: unsigned commands are then ignored")
    v.set_defaults(func=cmd_fake_vehicle)
