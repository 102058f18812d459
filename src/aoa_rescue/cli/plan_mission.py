"""``plan-mission SCENARIO.toml --out DIR [--json]``: design, build, validate and write every mission."""

from __future__ import annotations

import argparse
import asyncio
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from aoa_rescue.errors import AoaRescueError
from aoa_rescue.link.policy import TransferPolicy

if TYPE_CHECKING:  # the planner (scipy, matplotlib) is imported by the command, not by every CLI call
    from aoa_rescue.plan.missions.items import Mission
    from aoa_rescue.plan.missions.output import MissionSet, VehicleSummary

__all__ = ["build_parser", "cmd_plan", "summary_json"]


def summary_json(ms: MissionSet, rows: list[VehicleSummary], out_dir: Path) -> dict[str, object]:
    """The JSON object of ``plan-mission --json``."""
    return {
        "scenario": ms.scenario.name,
        "out": str(out_dir),
        "teams": [
            {
                "team": tp.team.name,
                "formation": tp.team.resolved_formation.value,
                "stops": tp.stops,
                "predicted_std_deg": round(tp.predicted_std_deg, 4),
                "pulses_per_stop": tp.pulses_per_stop,
                "monte_carlo_one_pulse_std_deg": round(tp.monte_carlo_std_deg, 4),
                "psi_opt_deg": None if tp.design.psi_opt_deg is None else round(tp.design.psi_opt_deg, 3),
                "files": [f"{tp.team.name}.geojson", f"{tp.team.name}.kml", f"{tp.team.name}.png"],
            }
            for tp in ms.plan.teams
        ],
        "predicted_std_deg": {tp.team.name: round(tp.predicted_std_deg, 4) for tp in ms.plan.teams},
        "vehicles": [
            {
                "team": r.team,
                "vehicle": r.vehicle,
                "role": r.role,
                "sysid": r.sysid,
                "files": list(r.files),
                "items": r.items,
                "path_m": r.path_m,
                "flight_s": r.flight_s,
            }
            for r in rows
        ],
    }


def _upload(ms: MissionSet, args: argparse.Namespace, console: Console) -> int:
    """Upload every mission concurrently with a progress display; one line per vehicle; 1 if any failed."""
    links = {(t.name, v.name): v.link for t, v in ms.scenario.all_vehicles()}
    jobs = [(m, links[(m.team, m.vehicle)]) for _, m in ms.missions()]
    from aoa_rescue.link.errors import LinkError
    from aoa_rescue.link.fleet import upload_all
    from aoa_rescue.link.transport import load_signing_key

    key = load_signing_key(args.signing_key)
    policy = TransferPolicy(retries=args.retries)
    progress = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[stage]}"),
        TimeElapsedColumn(),
        console=console,
        transient=True,
    )
    steps = {"upload": 0, "verify": 1, "done": 2, "failed": 2}
    with progress:
        tasks = {m.label: progress.add_task(m.label, total=2, stage="waiting") for m, _ in jobs}

        def on_stage(m: Mission, stage: str) -> None:
            progress.update(tasks[m.label], completed=steps[stage], stage=stage)

        if args.backend == "mavsdk":
            from aoa_rescue.link.mavsdk_backend import mavsdk_upload_all

            if key is not None:
                raise LinkError("--backend mavsdk: signing is supported by the pymavlink backend only")
            outcomes = asyncio.run(mavsdk_upload_all(jobs, on_stage=on_stage))
        else:
            outcomes = asyncio.run(upload_all(jobs, policy=policy, signing_key=key, on_stage=on_stage))
    for o in outcomes:
        console.print(o.line(), style=None if o.ok else "bold red", highlight=False, soft_wrap=True)
    return 0 if all(o.ok for o in outcomes) else 1


def cmd_plan(args: argparse.Namespace, console: Console) -> int:
    """Plan every team of the scenario, write its missions and, with ``--upload``, upload them."""
    from aoa_rescue.link.transport import load_signing_key
    from aoa_rescue.plan.missions.output import prepare, write_mission_set
    from aoa_rescue.plan.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    if args.upload:
        load_signing_key(args.signing_key)  # a bad key file fails before anything is planned or written
    with console.status("designing trajectories and checking safety…"):
        ms = prepare(scenario)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise AoaRescueError(f"--out {out}: exists and is not a directory")
    rows = write_mission_set(ms, out)
    if args.json:
        print(json.dumps(summary_json(ms, rows, out)))
        return _upload(ms, args, Console(stderr=True)) if args.upload else 0
    sigma = {tp.team.name: tp.predicted_std_deg for tp in ms.plan.teams}
    t = Table(title=f"{scenario.name}: missions written to {out}")
    for col in ("team", "vehicle", "sysid", "items", "path (m)", "flight (s)", "predicted AoA σ"):
        t.add_column(col, justify="right" if col not in ("team", "vehicle") else "left", overflow="fold")
    for r in rows:
        t.add_row(
            r.team,
            r.vehicle,
            str(r.sysid),
            str(r.items),
            f"{r.path_m:.1f}",
            f"{r.flight_s:.0f}",
            f"{sigma[r.team]:.2f}°",
        )
    console.print(t)
    console.print("take-off points (put each drone here before start):", highlight=False)
    for _, m in ms.missions():
        console.print(f"  {m.label}: {m.home_lat_e7 / 1e7:.7f}, {m.home_lon_e7 / 1e7:.7f}", highlight=False)
    return _upload(ms, args, console) if args.upload else 0


def build_parser() -> argparse.ArgumentParser:
    """The ``plan-mission`` argument parser."""
    p = argparse.ArgumentParser(prog="plan-mission", description=__doc__)
    _arguments(p)
    return p


def add_parser(sub: Any) -> None:
    """``aoa-rescue plan-mission``: the same command as the ``plan-mission`` program."""
    _arguments(
        sub.add_parser("plan-mission", help="plan every team, write and check its missions (--upload)")
    )


def _arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario file (TOML, see docs/scenario.md)")
    p.add_argument("--out", required=True, help="output directory for the mission files")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.add_argument("--upload", action="store_true", help="upload each mission to its vehicle and verify it")
    p.add_argument("--signing-key", help="MAVLink 2 signing key file (else $AOA_MAVLINK_KEY, else unsigned)")
    p.add_argument(
        "--backend",
        choices=["pymavlink", "mavsdk"],
        default="pymavlink",
        help="mission-protocol client for --upload (default: ours, on pymavlink)",
    )
    p.add_argument(
        "--retries",
        type=int,
        default=TransferPolicy().retries,
        help="resends per protocol step before a vehicle is declared failed (spec: 5)",
    )
    p.set_defaults(func=cmd_plan)
