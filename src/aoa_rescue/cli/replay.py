"""``aoa-rescue replay``: recompute an operation's estimates and decisions from its store."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table


def cmd_replay(args: argparse.Namespace, console: Console) -> int:
    """Recompute every estimate from a store and compare with the estimates it recorded; with several
    stores, fuse them together (every team's bearing and the fix)."""
    from aoa_rescue.ground.run import replay

    if len(args.db) > 1:
        return _merged(args.db, console)
    est, stored, decisions = replay(Path(args.db[0]))
    same = True
    t = Table(title=f"replay of {args.db[0]}")
    for col in ("team", "bearing", "σ", "stops", "recorded bearing", "same"):
        t.add_column(col, justify="right")
    for e, s in zip(est.teams, stored, strict=False):
        b = round(e.bearing_deg, 4) if e.status.value == "estimate" else None
        ok = b == s.get("bearing_deg") and (None if b is None else round(e.std_deg, 4)) == s.get("std_deg")
        same &= ok
        t.add_row(
            e.team,
            "–" if b is None else f"{b:.4f}°",
            "–" if b is None else f"{e.std_deg:.4f}°",
            str(len(e.stops_used)),
            str(s.get("bearing_deg")),
            "yes" if ok else "NO",
        )
    console.print(t)
    if decisions:
        d = Table(title="in-flight decisions")
        for col in ("team", "after stop", "decision", "recorded", "replayed", "same"):
            d.add_column(col, justify="right")
        for r in decisions:
            same &= r.same
            d.add_row(
                r.decision.team,
                str(r.decision.stop + 1),
                r.decision.kind,
                _outcome_text(r.decision.outcome),
                _outcome_text(r.replayed),
                "yes" if r.same else "NO",
            )
        console.print(d)
    console.print(
        "replay matches the recorded estimates and decisions"
        if same
        else "replay DIFFERS from what the operation recorded"
    )
    return 0 if same else 1


def _merged(paths: list[str], console: Console) -> int:
    """Several stores fused: each team's bearing and the fix they cross into."""
    from aoa_rescue.ground.run import merged_estimate

    _, est = merged_estimate([Path(p) for p in paths])
    t = Table(title=f"{len(paths)} stores fused")
    for col in ("team", "bearing", "σ", "95 %", "stops"):
        t.add_column(col, justify="right")
    for e in est.teams:
        if e.status.value != "estimate":
            t.add_row(e.team, "–", "–", "–", "0")
            continue
        lo, hi = e.ci95_deg
        t.add_row(
            e.team,
            f"{e.bearing_deg:.4f}°",
            f"{e.std_deg:.4f}°",
            f"{lo:.2f}–{hi:.2f}°",
            str(len(e.stops_used)),
        )
    console.print(t)
    fix = est.fix
    if fix is None:
        console.print("no fix: fewer than two teams have a bearing", highlight=False)
    else:
        el = fix.ellipse
        console.print(
            f"fix: {fix.lat_deg:.6f}, {fix.lon_deg:.6f}  95 % ellipse {el.semi_major_m:.1f} × {el.semi_minor_m:.1f} m",
            highlight=False,
        )
    for e in est.teams:
        for w in e.warnings:
            console.print(
                f"note ({e.team}): {w}", style="bold red" if w.startswith("AMBIGUOUS") else "yellow"
            )
    return 0


def _outcome_text(o: dict[str, object]) -> str:
    """A decision's outcome in a table cell."""
    if "met" in o:
        half = o["half_deg"]
        return (
            f"{'met' if o['met'] else 'not met'} ±{half:.2f}°" if isinstance(half, float) else "no interval"
        )
    if o.get("bearing_deg") is None:
        return "no bearing"
    extra = f", +{o['extended']} stop(s)" if o.get("extended") else ""
    return f"toward {o['bearing_deg']:.2f}°{extra}" + (f" ({o['result']})" if "result" in o else "")


def add_parser(sub: Any) -> None:
    """The ``replay`` subcommand's arguments."""
    p2 = sub.add_parser("replay", help="recompute the estimates from an operation's store")
    p2.add_argument(
        "db",
        nargs="+",
        help="the SQLite store (out/<scenario>/operation.db, or its directory); several: fused together "
        "(each team's own store, or a command post's per team operation)",
    )
    p2.set_defaults(func=cmd_replay)
