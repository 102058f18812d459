"""``aoa-rescue design``: one team's stops, ψ_opt, the Cramér–Rao bound and the Monte-Carlo variance."""

from __future__ import annotations

import argparse
import json
import math
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.table import Table

from aoa_rescue.cli.common import UserError

if TYPE_CHECKING:
    from aoa_rescue.science.design import DesignResult


def _phi0(args: argparse.Namespace) -> float | None:
    if args.phi0_deg is not None:
        if not math.isfinite(args.phi0_deg):
            raise UserError(f"--phi0-deg must be finite, got {args.phi0_deg}")
        return math.radians(args.phi0_deg)
    return None


MAX_STOPS = 200  # as a scenario allows
MAX_TRIALS = 10_000_000


def _design(args: argparse.Namespace) -> DesignResult:
    from aoa_rescue.science import design  # scipy: imported by the command, not by every CLI call
    from aoa_rescue.science.measurement import DtoaNoise

    if args.stops is not None and not 1 <= args.stops <= MAX_STOPS:
        raise UserError(f"--stops must be 1–{MAX_STOPS}, got {args.stops}")
    if not 1 <= args.trials <= MAX_TRIALS:
        raise UserError(f"--trials must be 1–{MAX_TRIALS:,}, got {args.trials}")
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


def add_parser(sub: Any) -> None:
    """The ``design`` subcommand's arguments."""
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
