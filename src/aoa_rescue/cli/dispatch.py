"""``aoa-rescue dispatch``: where the next team should set up, from an operation's store."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from aoa_rescue.cli.common import UserError


def cmd_dispatch(args: argparse.Namespace, console: Console) -> int:
    """Suggest the next teams' sites (``aoa_rescue.ground.dispatch``), print and write them."""
    from aoa_rescue.ground.dispatch import write_dispatch
    from aoa_rescue.ground.next_site import area_text
    from aoa_rescue.ground.run import dispatch
    from aoa_rescue.plan.scenario import load_scenario

    if not 1 <= args.teams <= 10:
        raise UserError(f"--teams must be 1–10, got {args.teams}")
    scenario = load_scenario(Path(args.scenario))
    store = Path(args.store)
    result = dispatch(scenario, store, args.teams, args.like)
    out = Path(args.out) if args.out else (store if store.is_dir() else store.parent)
    paths = write_dispatch(result, out)
    if args.json:
        print(json.dumps(result.to_json() | {"files": [str(p) for p in paths]}, indent=1))
        return 0
    t = Table(title=f"next team sites (teams like {result.like.name}, σ {result.std_deg:.2f}° each)")
    for col in ("#", "latitude", "longitude", "from the estimate", "crossing", "95 % area after"):
        t.add_column(col, justify="right")
    for s in result.sites:
        t.add_row(
            str(s.rank), f"{s.lat_deg:.6f}", f"{s.lon_deg:.6f}", f"{s.distance_m:.0f} m",
            f"{s.crossing_deg:.0f}°", area_text(s.expected_area_m2),
        )  # fmt: skip
    console.print(t)
    console.print(
        f"bearings from {', '.join(result.used)}; the 95 % area they leave now: {area_text(result.now_area_m2)}"
        + (f"; no bearing yet from {', '.join(result.ignored)}" if result.ignored else ""),
        highlight=False,
    )
    console.print(f"a suggestion, not a plan: wrote {', '.join(str(p) for p in paths)}", highlight=False)
    return 0


def add_parser(sub: Any) -> None:
    """The ``dispatch`` subcommand's arguments."""
    p = sub.add_parser("dispatch", help="where the next team should set up, from an operation's store")
    p.add_argument("scenario", help="the scenario: its [search] area and the team the next ones are like")
    p.add_argument("--store", required=True, help="the operation's store (operation.db, or its directory)")
    p.add_argument("--teams", type=int, default=1, help="how many next sites, in order (default 1)")
    p.add_argument("--like", help="the scenario team the next ones are equipped like (default: the first)")
    p.add_argument("--out", help="where to write dispatch.geojson, .kml, -teams.toml (default: the store's)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_dispatch)
