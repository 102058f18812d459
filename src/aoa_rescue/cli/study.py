"""``aoa-rescue study adaptive``: the static plan against the adaptive operation on the synthetic path."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rich import box
from rich.console import Console
from rich.table import Table

from aoa_rescue.cli.common import UserError, progress_bar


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
    with progress_bar(console) if console.is_terminal else contextlib.nullcontext() as bar:
        task = bar.add_task("configurations", total=total) if bar is not None else None

        def tick(line: str) -> None:
            if bar is not None and task is not None:
                bar.advance(task, 1)
            else:
                print(f"study: {line}, {time.monotonic() - t0:.0f} s", flush=True)

        rows = run_adaptive_study(Path(args.out), args.operations, args.seed, tick)
    # fits 80 columns without breaking a word: short headers on two lines, no side borders, each value
    # column as wide as its widest value
    t = Table(
        title=f"the static plan sure at 2× the noise (95) against adaptive (A), {args.operations} operations each",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
    )
    for col, width in (
        ("form", 4),
        ("target", 6),
        ("noise\nplanned", 7),
        ("true", 4),
        ("stops\n95→A", 8),
        ("flight s\n95→A", 7),
        ("met\n95→A", 9),
        ("cover %\n95/A", 9),
    ):
        t.add_column(col, min_width=width)
    for s_row in (r for r in rows if r.method == "assured"):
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
            f"{s_row.coverage * 100:.1f}/{a.coverage * 100:.1f}"
            + ("" if s_row.covered_ok and a.covered_ok else " OUT"),
        )  # fmt: skip
    console.print(t)
    sm = summary(rows)
    cov = sm["coverage_in_band"]
    console.print(
        f"flight time saved against the plan sure at 2× the noise, averaged over the true noises and then "
        f"the {len(savings(rows))} plans: {sm['mean_saving']:.0%} (against the plan for the planned noise, "
        f"which misses its target when the noise is higher: "
        f"{sm['mean_saving_against_the_planned_noise_plan']:.0%}); it does not pay for "
        f"{', '.join(sm['does_not_pay']) or 'none'}; target met at least as often: "
        f"{sm['target_met_at_least_as_often']}; coverage in its band: static {cov['static']}, sure "
        f"{cov['assured']}, adaptive {cov['adaptive']} of {cov['of']}",
        highlight=False,
    )
    console.print(
        f"wrote adaptive.csv, summary.json, adaptive.png to {args.out} in {time.monotonic() - t0:.0f} s"
    )
    return 0


def add_parser(sub: Any) -> None:
    """The ``study`` subcommand's arguments."""
    st = sub.add_parser("study", help="studies on the fast synthetic path: `study adaptive`")
    st.add_argument(
        "name", choices=["adaptive"], help="adaptive: the static plan against the adaptive operation"
    )
    st.add_argument("--out", required=True, help="output directory")
    st.add_argument("--operations", type=int, default=2000, help="operations per configuration and method")
    st.add_argument("--seed", type=int, default=12)
    st.set_defaults(func=cmd_study)
