"""What the commands share: the user-error type and small helpers."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

if TYPE_CHECKING:
    from aoa_rescue.plan.scenario import LatLon
    from aoa_rescue.web.server import WebConfig

__all__ = ["UserError", "home_lat_lon", "progress_bar", "web_config"]


class UserError(Exception):
    """A problem with what the user asked for: printed as one line, exit status 2."""


def progress_bar(console: Console) -> Progress:
    """A progress bar with counts, the elapsed time and the time still to go, kept on screen."""
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )


def home_lat_lon(text: str, flag: str = "--home") -> tuple[float, float]:
    """``LAT,LON`` in degrees, as the flag ``flag`` gave it (a bad one is a one-line error naming it)."""
    try:
        lat_s, lon_s = text.split(",")
        lat, lon = float(lat_s), float(lon_s)
    except ValueError:
        raise UserError(f"{flag} must be LAT,LON in degrees, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):  # NaN fails both comparisons
        raise UserError(f"{flag} out of range: {text!r}")
    return lat, lon


def add_web_arguments(p: argparse.ArgumentParser) -> None:
    """The map page's flags, as every command that serves it takes them (read by ``web_config``)."""
    p.add_argument(
        "--web", action="store_true", help="also serve the map page (its address is in the event log)"
    )
    p.add_argument(
        "--listen", help="IP:PORT of the map page (default 127.0.0.1:8080; other addresses need its token)"
    )
    p.add_argument("--tiles", help="offline raster basemap for the map page (MBTiles file)")
    p.add_argument(
        "--require-token",
        action="store_true",
        help="the map page asks for its token on a loopback address too (a machine others log in to)",
    )


def web_config(args: argparse.Namespace, operator: LatLon | None) -> WebConfig | None:
    """The map page's configuration from ``--web``, ``--listen``, ``--tiles`` and ``--require-token`` (None
    without any of them): a busy port or a bad archive is a one-line error before anything starts."""
    if not (args.web or args.listen or args.tiles or args.require_token):
        return None
    from aoa_rescue.web.server import MBTiles, WebConfig, check_listen_free, parse_listen

    host, port = parse_listen(args.listen or "127.0.0.1:8080")
    check_listen_free(host, port)
    tiles = Path(args.tiles) if args.tiles else None
    if tiles is not None:
        MBTiles(tiles).close()
    return WebConfig(host, port, tiles, operator, require_token=args.require_token)
