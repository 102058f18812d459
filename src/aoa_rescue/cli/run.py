"""``aoa-rescue run``: the whole operation, live, with its warnings as they happen and its result at the end."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table


def _live_table(p: object) -> Table:
    from aoa_rescue.ground.run import Progress as OpProgress

    assert isinstance(p, OpProgress)
    t = Table(title=f"aoa-rescue: {p.stage}, {p.reports} reports", title_justify="left")
    for col in ("vehicle", "item", "team", "bearing", "σ", "stops"):
        t.add_column(col, overflow="fold")
    est = {e.team: e for e in p.estimate.teams} if p.estimate else {}
    for label, total in p.totals.items():
        team = label.split("/")[0]
        e = est.get(team)
        ok = e is not None and e.status.value == "estimate"
        t.add_row(
            label,
            f"{p.reached.get(label, 0)}/{total}",
            team,
            f"{e.bearing_deg:.2f}°" if ok and e else "–",
            f"{e.std_deg:.2f}°" if ok and e else "–",
            str(len(e.stops_used)) if e else "0",
        )
    return t


def _fleet(args: argparse.Namespace, scenario: Any) -> Any:
    """``--simulate``: fake vehicles with their onboard agents, on the field's path (``simfleet``)."""
    from aoa_rescue.simulation.fleet import SimulatedFleet

    return SimulatedFleet(scenario) if args.simulate else None


def _progress_lines() -> Callable[[object], None]:
    """An ``on_progress`` that prints one line per new stage and per stop a vehicle completes."""
    from aoa_rescue.ground.run import Progress as OpProgress

    said: dict[str, object] = {}

    def line(p: object) -> None:
        assert isinstance(p, OpProgress)
        if said.get("") != p.stage:
            said[""] = p.stage
            print(f"{p.stage}", flush=True)
        for level, text in p.events:  # what the ground says while it flies: a stop without reports, …
            print(f"{level}: {text}", flush=True)
        for label, (done, planned) in p.stops.items():
            if done and said.get(label) != done:
                said[label] = done
                print(f"{label}: stop {done}/{planned} done, {p.reports} reports accepted", flush=True)

    return line


def _say_events(p: object, console: Console) -> None:
    """Print the ground's new warnings and errors as they happen, and the notes that withdraw one: an
    error is for the operator to act on now, a warning may change the answer, a note informs."""
    from aoa_rescue.ground.run import Progress as OpProgress

    assert isinstance(p, OpProgress)
    styles = {"error": "bold red", "warning": "yellow", "note": "cyan"}  # act now · may change it · FYI
    for level, text in p.events:
        console.print(f"{level}: {text}", style=styles.get(level, ""), highlight=False)


def cmd_run(args: argparse.Namespace, console: Console) -> int:
    """The whole operation; with ``--simulate`` fake vehicles and, if no broker is named, the embedded one."""
    import asyncio
    import signal

    from rich.live import Live

    from aoa_rescue.ground.run import OperationResult, run_operation
    from aoa_rescue.link.transport import load_signing_key
    from aoa_rescue.plan.scenario import load_scenario
    from aoa_rescue.simulation.truth import with_truth

    scenario = load_scenario(args.scenario)
    out = Path(args.out or f"out/{scenario.name}")
    key = load_signing_key(args.signing_key)

    async def terminable(on_progress: Callable[[object], None]) -> OperationResult:
        # SIGTERM (systemd, kill) as Ctrl-C: the operation is cancelled once, and says what it has
        me = asyncio.current_task()
        assert me is not None
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, me.cancel)
        return await run_operation(
            scenario,
            out,
            fleet=_fleet(args, scenario),
            on_progress=on_progress,
            signing_key=key,
            broker=args.broker,
            fly_without=frozenset(args.fly_without),
        )

    def operate(on_progress: Callable[[object], None]) -> OperationResult:
        result = asyncio.run(terminable(on_progress))
        return with_truth(result, scenario) if args.simulate else result  # the simulation knows the truth

    if args.json:  # stdout is the document; what the ground says while it flies goes to stderr, live
        err = Console(stderr=True)
        result = operate(lambda p: _say_events(p, err))
        print(json.dumps(result.to_json()))
        _say_incomplete(result, Console(stderr=True))
        return 0 if result.complete else 1
    if console.is_terminal:
        with Live(console=console, refresh_per_second=8, transient=True) as live:

            def show(p: object) -> None:
                live.update(_live_table(p))
                _say_events(p, live.console)

            result = operate(show)
    else:  # a log or a pipe: a plain line per stage and per stop, as it happens
        result = operate(_progress_lines())
    t = Table(
        title=f"{scenario.name}: final estimates ({result.counts.get('accepted', 0)} reports accepted, "
        f"{sum(v for k, v in result.counts.items() if k.startswith('rejected'))} rejected)"
    )
    for col in ("team", "bearing", "σ", "95 % interval", "stops", "true bearing", "error / σ"):
        t.add_column(col, justify="right", overflow="fold")
    teams: list[dict[str, Any]] = result.to_json()["teams"]  # type: ignore[assignment]
    for d in teams:
        ci = d.get("ci95_deg")
        amb = d.get("mirror_bearing_deg")
        t.add_row(
            d["name"],
            (f"{d['bearing_deg']:.2f}° or {amb:.2f}° ?" if amb is not None else f"{d['bearing_deg']:.2f}°")
            if d.get("bearing_deg") is not None
            else "–",
            f"{d['std_deg']:.2f}°" if d.get("std_deg") is not None else "–",
            f"{ci[0]:.2f}–{ci[1]:.2f}°" if ci else "–",
            str(d["stops_used"]),
            f"{d['true_bearing_deg']:.2f}°" if "true_bearing_deg" in d else "",
            f"{d['error_sigma']:+.2f}" if "error_sigma" in d else "",
        )
    console.print(t)
    est = result.estimate
    if est is not None and est.fix is not None:
        el = est.fix.ellipse
        line = (
            f"fix: {est.fix.lat_deg:.6f}, {est.fix.lon_deg:.6f}  95 % ellipse {el.semi_major_m:.1f} × "
            f"{el.semi_minor_m:.1f} m (major axis {el.major_bearing_deg:.0f}°)"
        )
        if result.fix_error_m is not None:
            line += f"; {result.fix_error_m:.1f} m from the true position"
        console.print(line, highlight=False)
    for line in result.decisions:  # what the ground decided in flight, and why
        console.print(f"decision: {line}", style="cyan", highlight=False)
    for e in est.teams if est else ():
        for w in e.warnings:
            loud = w.startswith("AMBIGUOUS")  # two candidate bearings: never one confident one
            console.print(f"note ({e.team}): {w}", style="bold red" if loud else "yellow", highlight=False)
    landed = [label for label, ok, _ in result.landings if ok]
    console.print(
        f"{len(landed)} of {len(result.landings)} vehicles landed, disarmed, mission complete",
        highlight=False,
    )
    if result.next_site:  # a suggestion for the incident commander, not part of the answer
        console.print(f"suggestion: {result.next_site} (aoa-rescue dispatch writes it)", highlight=False)
    console.print(f"operation {result.op}: missions and store in {out}", highlight=False)
    return 0 if _say_incomplete(result, console) else 1


def _say_incomplete(result: object, console: Console) -> bool:
    """Print, loudly, each vehicle whose reports did not all arrive; True when nothing is missing."""
    from aoa_rescue.ground.run import OperationResult

    assert isinstance(result, OperationResult)
    for g in result.gaps:
        if not g.missing:
            continue
        lost = f"{g.team}/{g.vehicle}" in result.lost
        where = ", ".join(
            f"seq {a}–{b}" + (f" (after stop {s0})" if s0 is not None else "") for a, b, s0, _ in g.ranges[:5]
        )
        console.print(
            f"{'note' if lost else 'INCOMPLETE'}: {g.team}/{g.vehicle} made {g.announced} reports, "
            f"{g.missing} never arrived ({where})" + (" — the vehicle was lost" if lost else ""),
            style="yellow" if lost else "bold red",
            highlight=False,
        )
    if result.ended_early:
        console.print(
            f"INCOMPLETE: the flight was not followed to its end ({result.ended_early}); the estimate "
            "above is what the store held then (aoa-rescue replay and console --attach read it)",
            style="bold red",
            highlight=False,
        )
    if result.bus_down_at_end:
        console.print(
            "INCOMPLETE: the broker was unreachable when the flight ended: what the vehicles measured "
            "meanwhile is not here, and their counts could not be checked",
            style="bold red",
            highlight=False,
        )
    for label in result.silent:
        console.print(
            f"INCOMPLETE: {label} flew, and the ground received no report from it",
            style="bold red",
            highlight=False,
        )
    for label in result.unmeasured:
        console.print(
            f"INCOMPLETE: {label} flew without measuring (--fly-without): the estimates above rest on "
            "the other vehicles alone",
            style="bold red",
            highlight=False,
        )
    if result.short_of_measured:
        console.print(
            "INCOMPLETE RESULT: the estimates above rest on fewer reports than were measured"
            + (
                f" (the flight was not followed to its end: {result.ended_early})"
                if result.ended_early
                else ""
            ),
            style="bold red",
            highlight=False,
        )
    return result.complete


def add_parser(sub: Any) -> None:
    """The ``run`` subcommand's arguments."""
    r = sub.add_parser(
        "run", help="a whole operation: plan, upload, fly, collect, fuse (--simulate: fake vehicles)"
    )
    r.add_argument("scenario")
    r.add_argument(
        "--simulate", action="store_true", help="fake vehicles and, with no broker named, the embedded one"
    )
    r.add_argument("--out", help="directory for missions and the store (default out/<scenario>)")
    r.add_argument("--json", action="store_true", help="print one JSON object at the end")
    r.add_argument("--signing-key", help="MAVLink 2 signing key file (else $AOA_MAVLINK_KEY, else unsigned)")
    r.add_argument("--broker", help="mqtt://HOST[:PORT] (overrides the scenario's)")
    r.add_argument(
        "--fly-without",
        action="append",
        default=[],
        metavar="TEAM/VEHICLE",
        help="let this vehicle fly though its onboard agent cannot measure (repeatable; else start is refused)",
    )
    r.set_defaults(func=cmd_run)
