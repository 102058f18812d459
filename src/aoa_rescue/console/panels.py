"""Text of the console's estimate panel shared by the pilot's console and the command post's: the next
team's suggested site, a team's bearing with its interval (an ambiguous one said loudly), the fix."""

from __future__ import annotations

import math

from rich.text import Text

from aoa_rescue.fusion.fix import Fix
from aoa_rescue.fusion.team import TeamEstimate
from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.ground.next_site import NextSite, area_text
from aoa_rescue.plan.scenario import LatLon

__all__ = ["fix_lines", "next_site_lines", "team_lines"]


def next_site_lines(ns: NextSite, lines: Text) -> None:
    """The next team's suggested site, on top (the panel may not show its end): how far and which way
    from the estimate, the crossing, the 95 % area now and after, and the keys that answer it."""
    site = ns.shown()
    if site is None or not site.sites:
        return
    s, (lat0, lon0) = site.sites[0], site.estimate_lat_lon
    e, n, _ = geodetic_to_enu(s.lat_deg, s.lon_deg, 0.0, lat0, lon0)
    way = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")[round(math.degrees(math.atan2(e, n)) / 45.0) % 8]
    lines.append(f"next team {s.distance_m:,.0f} m {way}, ×{s.crossing_deg:.0f}°\n", style="yellow")
    answer = "accepted" if ns.accepted else "n accept · d dismiss"
    lines.append(f" {area_text(site.now_area_m2)}→{area_text(s.expected_area_m2)} {answer}\n", style="dim")
    if site.counted_measuring:  # the area after counts teams still measuring: said, not hidden
        lines.append(f" with {','.join(site.counted_measuring)} measuring\n", style="dim")


def team_lines(t: TeamEstimate, planned: int, lines: Text) -> None:
    """A team's bearing ± σ with its stops, both candidates of an ambiguous one, the 95 % interval."""
    if t.status.value != "estimate":
        lines.append(f"{t.team[:7]:7} waiting for reports\n")
        return
    lo, hi = t.ci95_deg
    K = max(planned, len(t.stops_used))  # a team that ended early may have begun one more
    lines.append(
        f"{t.team[:7]:7} {t.bearing_deg:6.2f}°±{t.std_deg:.2f} {len(t.stops_used)}/{K}\n",
        style="bold" if len(t.stops_used) == K else "",
    )
    if t.mirror_bearing_deg is not None:  # two candidates: said as loudly as the console can
        lines.append(f" AMBIGUOUS: or {t.mirror_bearing_deg:.1f}°\n", style="bold red")
    lines.append(f" 95% {lo:.1f}–{hi:.1f}°\n")


def fix_lines(fix: Fix, you: LatLon, lines: Text) -> None:
    """The fix, its 95 % ellipse's half-axes, and the distance and bearing to it from ``you``."""
    el = fix.ellipse
    e, n, _ = geodetic_to_enu(fix.lat_deg, fix.lon_deg, 0.0, you.lat_deg, you.lon_deg)
    lines.append(
        f"fix {fix.lat_deg:.5f},{fix.lon_deg:.5f} ±{el.semi_major_m:.0f}×{el.semi_minor_m:.0f}m\n"
        f" you→fix {math.hypot(float(e), float(n)):.0f} m "
        f"{math.degrees(math.atan2(float(e), float(n))) % 360:.0f}°",
        style="bold green",
    )
