"""Text drawings for the console: a local map of teams, bearing lines and the fix; a compass rose."""

from __future__ import annotations

import math

import numpy as np

from aoa_rescue.fusion.operation import OperationEstimate
from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.plan.planning import TeamPlan
from aoa_rescue.plan.scenario import Scenario

__all__ = ["compass", "fix_map", "rose_with_geometry"]

_ARROWS = "↑↗→↘↓↙←↖"


def compass(bearing_deg: float | None, std_deg: float | None) -> str:
    """One line: the first team's bearing as an arrow, with its σ."""
    if bearing_deg is None or std_deg is None or not math.isfinite(bearing_deg) or not math.isfinite(std_deg):
        return "compass: –"
    arrow = _ARROWS[round(bearing_deg / 45.0) % 8]
    return f"compass N {arrow} {bearing_deg:.1f}° ± {std_deg:.2f}°"


def rose_with_geometry(plan: TeamPlan, bearing_deg: float | None, size: int = 7) -> str:
    """A compass rose for one team: N at the top, the CR (+), its ERs' stops (1, 2, …), the bearing (*)."""
    w, h = 2 * size + 1, size
    grid = [[" "] * w for _ in range(h)]
    cx, cy = size, size // 2
    grid[0][cx], grid[cy][cx] = "N", "+"
    pts = plan.stops_en_m.reshape(-1, 2)
    r = float(np.max(np.hypot(pts[:, 0], pts[:, 1]))) or 1.0
    for m in range(plan.stops_en_m.shape[1]):
        for e, n in plan.stops_en_m[:, m]:
            c, row = cx + round(e / r * size), cy - round(n / r * (h // 2))
            if 0 <= row < h and 0 <= c < w and grid[row][c] == " ":
                grid[row][c] = str(m + 1)
    if bearing_deg is not None:
        phi = math.radians(90.0 - bearing_deg)
        for k in range(1, size + 1):
            c, row = cx + round(k * math.cos(phi)), cy - round(k * math.sin(phi) / 2)
            if 0 <= row < h and 0 <= c < w and grid[row][c] == " ":
                grid[row][c] = "*"
    return "\n".join("".join(x) for x in grid) + f"\n{plan.team.name[:6]}: + CR, 1/2 ER stops, * bearing"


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
        el = fix.ellipse
        major = math.radians(90.0 - el.major_bearing_deg)
        for a in np.linspace(0.0, 2 * math.pi, 48, endpoint=False):  # the 95 % ellipse, where it spans cells
            u, v = el.semi_major_m * math.cos(a), el.semi_minor_m * math.sin(a)
            rc = cell(
                fix.east_m + u * math.cos(major) - v * math.sin(major),
                fix.north_m + u * math.sin(major) + v * math.cos(major),
            )
            if rc is not None and grid[rc[0]][rc[1]] in " ·":
                grid[rc[0]][rc[1]] = "o"
        rc = cell(fix.east_m, fix.north_m)
        if rc is not None:
            grid[rc[0]][rc[1]] = "X"
    scale_m = span / width * 10
    return "\n".join("".join(r) for r in grid) + f"\nN↑ 10 chars ≈ {scale_m:.0f} m  X fix o 95%"
