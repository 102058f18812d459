"""Text drawings for the console: a local map of teams, bearing lines and the fix; a compass rose."""

from __future__ import annotations

import math

from ..fusion.operation import OperationEstimate
from ..geodesy import geodetic_to_enu
from ..scenario import Scenario

__all__ = ["compass", "fix_map"]

_ARROWS = "↑↗→↘↓↙←↖"


def compass(bearing_deg: float | None, std_deg: float | None) -> str:
    """One line: the first team's bearing as an arrow, with its σ."""
    if bearing_deg is None or std_deg is None:
        return "compass: –"
    arrow = _ARROWS[round(bearing_deg / 45.0) % 8]
    return f"compass N {arrow} {bearing_deg:.1f}° ± {std_deg:.2f}°"


def fix_map(scenario: Scenario, est: OperationEstimate | None, *, width: int, height: int) -> str:
    """Teams as their initials, bearing lines as dots, the fix as X, North up, on a width × height grid."""
    ref = scenario.teams[0].center
    pts = {}
    for t in scenario.teams:
        e, n, _ = geodetic_to_enu(t.center.lat_deg, t.center.lon_deg, 0.0, ref.lat_deg, ref.lon_deg)
        pts[t.name] = (float(e), float(n))
    fix = est.fix if est else None
    xs = [p[0] for p in pts.values()] + ([fix.east_m] if fix else [])
    ys = [p[1] for p in pts.values()] + ([fix.north_m] if fix else [])
    span = max(max(xs) - min(xs), max(ys) - min(ys), 50.0) * 1.15
    cx, cy = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
    sx, sy = (width - 1) / span, (height - 1) / span * 2.0  # a character is about twice as tall as wide
    scale = min(sx, sy * 0.5)
    grid = [[" "] * width for _ in range(height)]

    def cell(x: float, y: float) -> tuple[int, int] | None:
        c = round((x - cx) * scale + (width - 1) / 2)
        r = round((height - 1) / 2 - (y - cy) * scale / 2.0)
        return (r, c) if 0 <= r < height and 0 <= c < width else None

    if est is not None:
        for te in est.teams:
            if te.status.value != "estimate":
                continue
            x0, y0 = pts[te.team]
            phi = math.radians(90.0 - te.bearing_deg)
            for k in range(1, 4 * width):
                d = k * span / (2 * width)
                rc = cell(x0 + d * math.cos(phi), y0 + d * math.sin(phi))
                if rc is not None and grid[rc[0]][rc[1]] == " ":
                    grid[rc[0]][rc[1]] = "·"
    for name, (x, y) in pts.items():
        rc = cell(x, y)
        if rc is not None:
            grid[rc[0]][rc[1]] = name[0].upper()
    if fix is not None:
        rc = cell(fix.east_m, fix.north_m)
        if rc is not None:
            grid[rc[0]][rc[1]] = "X"
    scale_m = span / width * 10
    return "\n".join("".join(r) for r in grid) + f"\nN↑  10 chars ≈ {scale_m:.0f} m   X fix"
