"""Command line: ``aoa-rescue design | figures | demo`` and ``plan-mission``.

Every user error ends in one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from aoa_rescue.errors import AoaRescueError
from aoa_rescue.science import design
from aoa_rescue.science.design import DesignResult
from aoa_rescue.science.measurement import DtoaNoise

__all__ = ["main", "plan_mission_main"]

PROG = "aoa-rescue"


class UserError(Exception):
    """A problem with what the user asked for: printed as one line, exit status 2."""


def _phi0(args: argparse.Namespace) -> float | None:
    if args.phi0_deg is not None:
        if not math.isfinite(args.phi0_deg):
            raise UserError(f"--phi0-deg must be finite, got {args.phi0_deg}")
        return math.radians(args.phi0_deg)
    return None


def _design(args: argparse.Namespace) -> DesignResult:
    noise = DtoaNoise(args.dtoa_sigma_m)
    phi0 = _phi0(args)
    common = {"seed": args.seed, "trials": args.trials, "phi0_rad": phi0}
    if args.target_std_deg is not None:
        return design.smallest_k(
            args.formation, args.radius_m, args.step_m, noise, args.target_std_deg, **common
        )
    if args.stops is None:
        raise UserError("give --stops K or --target-std-deg T")
    if args.formation == "trf":
        return design.trf_design(args.radius_m, args.step_m, args.stops, noise, **common)
    if args.stops < 2:
        raise UserError(f"--stops must be ≥ 2 for the DRF (one stop cannot fix a bearing), got {args.stops}")
    return design.op1(args.radius_m, args.step_m, args.stops, noise, **common)


def design_summary(args: argparse.Namespace, res: DesignResult) -> dict[str, object]:
    """The JSON object of ``aoa-rescue design --json``."""
    mc = res.monte_carlo
    return {
        "formation": args.formation,
        "stops": res.formation.stops,
        "psi_opt_deg": round(res.psi_opt_deg, 4)
        if args.formation == "drf" and res.psi_opt_deg is not None
        else None,
        "var_deg2": mc.var_deg2,
        "var_se_deg2": mc.var_se_deg2,
        "std_deg": mc.std_deg,
        "crlb_deg2": res.crlb_deg2,
        "predicted_std_deg": res.predicted_std_deg,
        "phi0_deg": mc.phi0_deg,
        "phi0": "uniform" if mc.phi0_deg is None else "fixed",
        "trials": mc.trials,
        "seed": args.seed,
        "radius_m": args.radius_m,
        "step_m": args.step_m,
        "dtoa_sigma_m": args.dtoa_sigma_m,
        "target_std_deg": args.target_std_deg,
        "status": res.status.value,
        "message": res.message,
        "stops_m": res.formation.stops_m.round(4).tolist(),
    }


def cmd_design(args: argparse.Namespace, console: Console) -> int:
    """Design one team's trajectory and print ψ_opt, the CRLB and the Monte-Carlo variance."""
    res = _design(args)
    summary = design_summary(args, res)
    if args.json:
        print(json.dumps(summary))
        return 0 if res.success else 1
    t = Table(title=f"{args.formation.upper()} design, {res.formation.stops} stops", show_header=False)
    if summary["psi_opt_deg"] is not None:
        t.add_row("ψ_opt", f"{summary['psi_opt_deg']:.2f}°")
    t.add_row(
        "φ0", "uniform per trial" if res.monte_carlo.phi0_deg is None else f"{res.monte_carlo.phi0_deg:g}°"
    )
    t.add_row("CRLB", f"{res.crlb_deg2:.4g} deg²  (σ ≥ {res.predicted_std_deg:.3f}°)")
    t.add_row(
        "Monte-Carlo variance",
        f"{res.monte_carlo.var_deg2:.4g} ± {res.monte_carlo.var_se_deg2:.2g} deg²  (σ = {res.monte_carlo.std_deg:.3f}°,"
        f" {res.monte_carlo.trials:,} trials, seed {args.seed})",
    )
    t.add_row("status", f"{res.status.value}: {res.message}")
    console.print(t)
    return 0 if res.success else 1


def _progress(console: Console) -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    )


def cmd_figures(args: argparse.Namespace, console: Console) -> int:
    """Write the paper's Fig. 2, 3(a), 3(b) and the claims summary to ``--out``; end with the claims table."""
    import contextlib
    import time

    from aoa_rescue.studies.figures import claims_table, write_figures

    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise UserError(f"--out {args.out}: exists and is not a directory")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers must be ≥ 1, got {args.workers}")
    total, done, t0 = 4 * 11, 0, time.monotonic()
    with _progress(console) if console.is_terminal else contextlib.nullcontext() as bar:
        task = bar.add_task("sweeps (K × ψ)", total=total) if bar is not None else None

        def tick(n: int) -> None:
            nonlocal done
            done += n
            if bar is not None and task is not None:
                bar.advance(task, n)
            else:  # not a terminal (a log, CI): one plain line per step
                print(f"sweeps: {done}/{total} rows, {time.monotonic() - t0:.0f} s", flush=True)

        summary = write_figures(
            Path(args.out),
            trials=args.trials,
            seed=args.seed,
            progress=tick,
            with_claims=not args.no_claims,
            workers=args.workers,
        )
    if "claims" in summary:
        t = Table(title="the paper's claims beside ours", show_lines=True)
        for col in ("claim", "paper", "ours", "verdict"):
            t.add_column(col, overflow="fold")
        for claim, paper, ours, verdict in claims_table(summary):
            t.add_row(claim, paper, ours, verdict, style=None if verdict == "agrees" else "yellow")
        console.print(t)
    console.print(f"wrote figures, CSV and summary.json to {args.out} in {time.monotonic() - t0:.0f} s")
    return 0


def cmd_study(args: argparse.Namespace, console: Console) -> int:
    """``study adaptive``: the static plan against the adaptive operation (``aoa_rescue.studies.adaptive``)."""
    import contextlib
    import time

    from aoa_rescue.studies.adaptive import (
        FORMATIONS,
        PLANNED_M,
        TARGETS_DEG,
        TRUE_FACTORS,
        run_adaptive_study,
        savings,
        summary,
    )

    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise UserError(f"--out {args.out}: exists and is not a directory")
    if args.operations < 100:
        raise UserError(f"--operations must be ≥ 100 (the coverage band needs them), got {args.operations}")
    total = len(FORMATIONS) * len(TARGETS_DEG) * len(PLANNED_M) * len(TRUE_FACTORS)
    t0 = time.monotonic()
    with _progress(console) if console.is_terminal else contextlib.nullcontext() as bar:
        task = bar.add_task("configurations", total=total) if bar is not None else None

        def tick(line: str) -> None:
            if bar is not None and task is not None:
                bar.advance(task, 1)
            else:
                print(f"study: {line}, {time.monotonic() - t0:.0f} s", flush=True)

        rows = run_adaptive_study(Path(args.out), args.operations, args.seed, tick)
    t = Table(title=f"static plan against adaptive operation, {args.operations} operations each")
    for col in (
        "formation",
        "target",
        "noise planned",
        "true",
        "stops S→A",
        "flight S→A (s)",
        "met S→A",
        "coverage S / A",
    ):
        t.add_column(col, overflow="fold")
    for s_row in (r for r in rows if r.method == "static"):
        a = next(
            r for r in rows
            if r.method == "adaptive"
            and (r.formation, r.target_deg, r.planned_m, r.true_factor)
            == (s_row.formation, s_row.target_deg, s_row.planned_m, s_row.true_factor)
        )  # fmt: skip
        t.add_row(
            s_row.formation.upper(), f"{s_row.target_deg:g}°", f"{s_row.planned_m * 100:.1f} cm", f"×{s_row.true_factor:g}",
            f"{s_row.stops:.1f}→{a.stops:.1f}", f"{s_row.flight_s:.0f}→{a.flight_s:.0f}",
            f"{s_row.met:.0%}→{a.met:.0%}",
            f"{s_row.coverage:.3f} / {a.coverage:.3f}" + ("" if s_row.covered_ok and a.covered_ok else " OUT"),
        )  # fmt: skip
    console.print(t)
    sm = summary(rows)
    console.print(
        f"flight time saved, averaged over the true noises and then the {len(savings(rows))} plans: "
        f"{sm['mean_saving']:.0%}; target met at least as often: {sm['target_met_at_least_as_often']}; "
        f"coverage in its band: static {sm['coverage_in_band']['static']}, adaptive "
        f"{sm['coverage_in_band']['adaptive']} of {sm['coverage_in_band']['of']}",
        highlight=False,
    )
    console.print(
        f"wrote adaptive.csv, summary.json, adaptive.png to {args.out} in {time.monotonic() - t0:.0f} s"
    )
    return 0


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
    """Print the ground's new warnings and errors as they happen (red for errors)."""
    from aoa_rescue.ground.run import Progress as OpProgress

    assert isinstance(p, OpProgress)
    for level, text in p.events:
        console.print(f"{level}: {text}", style="red" if level == "error" else "yellow", highlight=False)


def cmd_run(args: argparse.Namespace, console: Console) -> int:
    """The whole operation; with ``--simulate`` fake vehicles and, if no broker is named, the embedded one."""
    import asyncio

    from rich.live import Live

    from aoa_rescue.ground.run import run_operation
    from aoa_rescue.link.transport import load_signing_key
    from aoa_rescue.plan.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    out = Path(args.out or f"out/{scenario.name}")
    key = load_signing_key(args.signing_key)
    if args.json:  # stdout is the document; what the ground says while it flies goes to stderr, live
        err = Console(stderr=True)
        result = asyncio.run(
            run_operation(
                scenario,
                out,
                fleet=_fleet(args, scenario),
                on_progress=lambda p: _say_events(p, err),
                signing_key=key,
            )
        )
        print(json.dumps(result.to_json()))
        _say_incomplete(result, Console(stderr=True))
        return 0 if result.complete else 1
    if console.is_terminal:
        with Live(console=console, refresh_per_second=8, transient=True) as live:

            def show(p: object) -> None:
                live.update(_live_table(p))
                _say_events(p, live.console)

            result = asyncio.run(
                run_operation(
                    scenario,
                    out,
                    fleet=_fleet(args, scenario),
                    on_progress=show,
                    signing_key=key,
                )
            )
    else:  # a log or a pipe: a plain line per stage and per stop, as it happens
        result = asyncio.run(
            run_operation(
                scenario, out, fleet=_fleet(args, scenario), on_progress=_progress_lines(), signing_key=key
            )
        )
    t = Table(
        title=f"{scenario.name}: final estimates ({result.counts.get('accepted', 0)} reports accepted, "
        f"{sum(v for k, v in result.counts.items() if k.startswith('rejected'))} rejected)"
    )
    for col in ("team", "bearing", "σ", "95 % interval", "stops", "true bearing", "error / σ"):
        t.add_column(col, justify="right", overflow="fold")
    teams: list[dict[str, Any]] = result.to_json()["teams"]  # type: ignore[assignment]
    for d in teams:
        ci = d.get("ci95_deg")
        t.add_row(
            d["name"],
            f"{d['bearing_deg']:.2f}°" if d.get("bearing_deg") is not None else "–",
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
            console.print(f"note ({e.team}): {w}", style="yellow", highlight=False)
    landed = [label for label, ok, _ in result.landings if ok]
    console.print(
        f"{len(landed)} of {len(result.landings)} vehicles landed, disarmed, mission complete",
        highlight=False,
    )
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
    if not result.complete:
        console.print(
            "INCOMPLETE RESULT: the estimates above rest on fewer reports than were measured",
            style="bold red",
            highlight=False,
        )
    return result.complete


def cmd_replay(args: argparse.Namespace, console: Console) -> int:
    """Recompute every estimate from a store and compare with the estimates it recorded."""
    from aoa_rescue.ground.run import replay

    est, stored, decisions = replay(Path(args.db))
    same = True
    t = Table(title=f"replay of {args.db}")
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
        lat, lon = _home(args.operator)
        operator = LatLon(lat, lon)

    web = None
    if args.web or args.listen or args.tiles:
        from aoa_rescue.web.server import MBTiles, WebConfig, parse_listen

        host, port = parse_listen(args.listen or "127.0.0.1:8080")
        tiles = Path(args.tiles) if args.tiles else None
        if tiles is not None:
            MBTiles(tiles).close()  # a bad archive is a one-line error before the console starts
        web = WebConfig(host, port, tiles, operator)

    def ground() -> Ground:
        fleet = SimulatedFleet(scenario) if args.simulate else None
        missions = prepare_operation(scenario, out, write=not args.attach)
        return Ground(missions, out, fleet=fleet, broker=args.broker, attach=args.attach, signing_key=key)

    ConsoleApp(ground, operator, web).run()  # a safety refusal or broker error is shown in the event log
    return 0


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
    asyncio.run(Agent(cfg).run())
    return 0


def _home(text: str) -> tuple[float, float]:
    try:
        lat_s, lon_s = text.split(",")
        lat, lon = float(lat_s), float(lon_s)
    except ValueError:
        raise UserError(f"--home must be LAT,LON in degrees, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise UserError(f"--home out of range: {text!r}")
    return lat, lon


def cmd_fake_vehicle(args: argparse.Namespace, console: Console) -> int:
    """Serve one fake vehicle until interrupted."""
    import asyncio

    from aoa_rescue.link.transport import load_signing_key, parse_endpoint
    from aoa_rescue.plan.scenario import Autopilot
    from aoa_rescue.simulation.autopilot.fake import FakeVehicle, FakeVehicleConfig

    lat, lon = _home(args.home)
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


def build_parser() -> argparse.ArgumentParser:
    """The ``aoa-rescue`` argument parser."""
    p = argparse.ArgumentParser(
        prog=PROG, description="Plan, fly and fuse DToA angle-of-arrival rescue missions."
    )
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("design", help="design one team's stopping points and predict its AoA accuracy")
    d.add_argument("--formation", choices=["drf", "trf"], required=True)
    d.add_argument("--stops", type=int, help="K, the number of stopping points")
    d.add_argument("--radius-m", type=float, required=True, help="L0, the explorer's start radius")
    d.add_argument("--step-m", type=float, required=True, help="d, the step between stops")
    d.add_argument("--dtoa-sigma-m", type=float, required=True, help="c·σn, the DToA noise as a length")
    g = d.add_mutually_exclusive_group()
    g.add_argument("--phi0-deg", type=float, help="a fixed true AoA (CCW from East)")
    g.add_argument("--phi0", choices=["uniform"], help="draw the true AoA uniformly per trial (default)")
    d.add_argument("--trials", type=int, default=100_000)
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--target-std-deg", type=float, help="choose the smallest K with σ below this")
    d.add_argument("--json", action="store_true", help="print one JSON object")
    d.set_defaults(func=cmd_design)

    f = sub.add_parser("figures", help="reproduce the paper's figures (PNG + CSV) and claims")
    f.add_argument("--out", required=True, help="output directory")
    f.add_argument("--trials", type=int, default=100_000, help="trials per (K, ψ) point")
    f.add_argument("--seed", type=int, default=2)
    f.add_argument("--no-claims", action="store_true", help="skip the claims checks")
    f.add_argument(
        "--workers",
        type=int,
        help="processes for the sweeps (default 1: numpy's threads already use the cores)",
    )
    f.set_defaults(func=cmd_figures)

    st = sub.add_parser("study", help="studies on the fast synthetic path: `study adaptive`")
    st.add_argument(
        "name", choices=["adaptive"], help="adaptive: the static plan against the adaptive operation"
    )
    st.add_argument("--out", required=True, help="output directory")
    st.add_argument("--operations", type=int, default=2000, help="operations per configuration and method")
    st.add_argument("--seed", type=int, default=12)
    st.set_defaults(func=cmd_study)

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
    r.set_defaults(func=cmd_run)

    c = sub.add_parser(
        "console", help="the operator console (keys: u upload, s start, h hold, r RTL, x export)"
    )
    c.add_argument("scenario")
    c.add_argument(
        "--simulate", action="store_true", help="fake vehicles and, with no broker named, the embedded one"
    )
    c.add_argument("--broker", help="mqtt://HOST[:PORT] (overrides the scenario's)")
    c.add_argument(
        "--attach",
        action="store_true",
        help="watch an operation `aoa-rescue run` drives (its store, the bus, telemetry); read-only",
    )
    c.add_argument("--operator", help="LAT,LON of the operator, for distance and bearing to the fix")
    c.add_argument("--out", help="directory for missions, store and exports (default out/<scenario>)")
    c.add_argument("--signing-key", help="MAVLink 2 signing key file (else $AOA_MAVLINK_KEY, else unsigned)")
    c.add_argument(
        "--web", action="store_true", help="also serve the map page (its address is in the event log)"
    )
    c.add_argument(
        "--listen", help="IP:PORT of the map page (default 127.0.0.1:8080; other addresses need its token)"
    )
    c.add_argument("--tiles", help="offline raster basemap for the map page (MBTiles file)")
    c.set_defaults(func=cmd_console)

    k = sub.add_parser("collect", help="the collector alone: one operation's reports into a store")
    k.add_argument("scenario")
    k.add_argument("--db", required=True, help="the operation's SQLite store")
    k.add_argument("--op", help="the operation id (taken from the store when it has one)")
    k.add_argument("--broker", help="mqtt://HOST[:PORT] (overrides the scenario's)")
    k.add_argument("--started-s", type=float, help="when the operation started (Unix s; default now)")
    k.set_defaults(func=cmd_collect)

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

    p2 = sub.add_parser("replay", help="recompute the estimates from an operation's store")
    p2.add_argument("db", help="the SQLite store (out/<scenario>/operation.db, or its directory)")
    p2.set_defaults(func=cmd_replay)
    return p


def run(argv: Sequence[str] | None, parser: argparse.ArgumentParser, prog: str) -> int:
    """Parse, dispatch, and turn every user error into one line with exit status 2."""
    args = parser.parse_args(argv)
    console = Console(stderr=False, width=None if sys.stdout.isatty() else 120)  # a log: no 80-column cut
    func: Callable[[argparse.Namespace, Console], int] = args.func
    try:
        return func(args, console)
    except AoaRescueError as exc:
        for line in exc.lines():
            print(f"{prog}: error: {line}", file=sys.stderr)
        return 2
    except (UserError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``aoa-rescue``."""
    return run(argv, build_parser(), PROG)


def plan_mission_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``plan-mission`` (see :mod:`aoa_rescue.plan.missions`)."""
    from aoa_rescue.cli.plan_mission import build_parser as build_plan_parser

    return run(argv, build_plan_parser(), "plan-mission")


if __name__ == "__main__":
    sys.exit(main())
