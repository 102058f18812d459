"""Command line: ``aoa-rescue COMMAND`` (a module per command) and ``plan-mission``.

Every user error ends in one line on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from rich.console import Console

from aoa_rescue.cli import (
    collect,
    command_post,
    console,
    design,
    dispatch,
    fake_vehicle,
    figures,
    onboard,
    plan_mission,
    replay,
    run,
    study,
)
from aoa_rescue.cli.common import UserError
from aoa_rescue.errors import AoaRescueError

__all__ = ["main", "plan_mission_main"]

PROG = "aoa-rescue"
COMMANDS = (
    design,
    plan_mission,
    figures,
    study,
    fake_vehicle,
    run,
    console,
    collect,
    command_post,
    onboard,
    replay,
    dispatch,
)


def build_parser() -> argparse.ArgumentParser:
    """The ``aoa-rescue`` argument parser: each command's module adds its own."""
    p = argparse.ArgumentParser(
        prog=PROG, description="Plan, fly and fuse DToA angle-of-arrival rescue missions."
    )
    sub = p.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_parser(sub)
    return p


def dispatch_command(argv: Sequence[str] | None, parser: argparse.ArgumentParser, prog: str) -> int:
    """Parse, dispatch, and turn every user error into one line with exit status 2."""
    args = parser.parse_args(argv)
    out = Console(stderr=False, width=None if sys.stdout.isatty() else 120)  # a log: no 80-column cut
    func: Callable[[argparse.Namespace, Console], int] = args.func
    try:
        return func(args, out)
    except AoaRescueError as exc:
        for line in exc.lines():
            print(f"{prog}: error: {line}", file=sys.stderr)
        return 2
    except (UserError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk, a read-only or vanished directory: the file and the reason
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"{prog}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``aoa-rescue``."""
    return dispatch_command(argv, build_parser(), PROG)


def plan_mission_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``plan-mission`` (see :mod:`aoa_rescue.plan.missions`)."""
    return dispatch_command(argv, plan_mission.build_parser(), "plan-mission")


if __name__ == "__main__":
    sys.exit(main())
