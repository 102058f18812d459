"""What the commands share: the user-error type and small helpers."""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

__all__ = ["UserError", "home_lat_lon", "progress_bar"]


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
