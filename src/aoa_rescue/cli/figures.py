"""``aoa-rescue figures``: the paper's figures (PNG + CSV) and its claims checked."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from aoa_rescue.cli.common import UserError, progress_bar


def cmd_figures(args: argparse.Namespace, console: Console) -> int:
    """Write the paper's Fig. 2, 3(a), 3(b) and the claims summary to ``--out``; end with the claims table."""
    import contextlib
    import math
    import time

    from aoa_rescue.studies.figures import claims_table, write_figures

    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise UserError(f"--out {args.out}: exists and is not a directory")
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers must be ≥ 1, got {args.workers}")
    total, done, t0 = 4 * 11, 0, time.monotonic()
    with progress_bar(console) if console.is_terminal else contextlib.nullcontext() as bar:
        task = bar.add_task("sweeps (K × ψ)", total=total) if bar is not None else None

        def tick(n: int) -> None:
            nonlocal done
            done += n
            if bar is not None and task is not None:
                bar.advance(task, n)
            else:  # not a terminal (a log, CI): one plain line per step
                spent = time.monotonic() - t0
                eta = spent / done * (total - done) if done else math.nan
                print(f"sweeps: {done}/{total} rows, {spent:.0f} s, ETA {eta:.0f} s", flush=True)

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


def add_parser(sub: Any) -> None:
    """The ``figures`` subcommand's arguments."""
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
