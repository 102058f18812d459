"""The operator's actions, one list for every front end (the console's keys, the map page's buttons).

Each has a name, a label, the console key, and the question to confirm it (``None``: no confirmation); the
front ends ask that question, then call :func:`perform`. Exports write the operation map as GeoJSON and KML;
the next team's suggested site (``next_site``) is accepted (its files written) or dismissed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aoa_rescue.ground.next_site import NextSite
from aoa_rescue.ground.service import Ground
from aoa_rescue.ground.vehicles import LANDED_ALT_M
from aoa_rescue.plan.missions.maps import features_kml
from aoa_rescue.plan.scenario import LatLon

__all__ = [
    "ACTIONS",
    "Action",
    "airborne",
    "export_map",
    "perform",
    "perform_site",
    "question_for",
    "write_map",
]


@dataclass(frozen=True)
class Action:
    """One operator action."""

    name: str
    label: str
    key: str
    question: str | None  # asked before it runs; None: runs at once
    panel: str = "fleet"  # where the map page puts its button: the fleet's bar, or "next_site"


ACTIONS: dict[str, Action] = {
    a.name: a
    for a in (
        Action("upload", "Upload", "u", None),
        Action("start", "Start", "s", "Arm and launch ALL vehicles?"),
        Action("hold", "Hold", "h", "Hold every vehicle where it is?"),
        Action("rtl", "RTL all", "r", "Return ALL vehicles to launch?"),
        Action("export", "Export", "x", None),
        Action("accept_site", "Accept site", "n", None, "next_site"),
        Action("dismiss_site", "Dismiss site", "d", None, "next_site"),
    )
}


def airborne(g: Ground) -> list[str]:
    """The vehicles that are flying now (armed, or above the landed altitude)."""
    return [
        v.label for v in g.vehicles.values() if v.armed or (v.alt_m is not None and v.alt_m >= LANDED_ALT_M)
    ]


def question_for(g: Ground, name: str) -> str | None:
    """The question action ``name`` asks now: its own, and for an upload while vehicles fly, whether to
    replace the missions they are flying (an experienced pilot's QGroundControl asks too)."""
    act = ACTIONS[name]
    flying = airborne(g)
    if name == "upload" and flying:
        return f"{len(flying)} vehicle(s) airborne: replace the missions they are flying?"
    return act.question


def write_map(out_dir: Path, doc: dict[str, Any], stem: str = "operation") -> tuple[Path, Path]:
    """Write ``stem.geojson`` and ``stem.kml`` into ``out_dir``; return both paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    gj, kml = out_dir / f"{stem}.geojson", out_dir / f"{stem}.kml"
    gj.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    kml.write_text(features_kml(doc), encoding="utf-8")
    return gj, kml


def export_map(g: Ground, operator: LatLon | None = None) -> tuple[Path, Path]:
    """The ``x`` export: the whole operation map now (plan, flown tracks, wedges, fix) next to the missions."""
    gj, kml = write_map(g.out_dir, g.map_geojson(operator))
    fix = g.estimate.fix if g.estimate else None
    what = "the fix and its ellipse" if fix is not None else "no fix yet"
    g.log("info", f"map exported ({what}) to {gj} and {kml.name}")
    return gj, kml


async def perform(g: Ground, name: str, operator: LatLon | None = None) -> bool:
    """Run one action by name (confirmation is the caller's); True when it did what it says."""
    if name == "upload":
        outcomes = await g.upload()
        return bool(outcomes) and all(o.ok for o in outcomes)
    if name == "start":
        return await g.start()
    if name == "hold":
        return await g.hold()
    if name == "rtl":
        return await g.rtl()
    if name == "export":
        export_map(g, operator)
        return True
    if ACTIONS[name].panel == "next_site":
        if g.attached:  # it writes files: the driving ground station's to do
            g.log("warning", "accept the next team's site: this console is attached (read-only)")
            return False
        return await perform_site(g.next_site, name)
    raise KeyError(name)


async def perform_site(ns: NextSite, name: str) -> bool:
    """Accept or dismiss the next team's suggested site (a ground station's or a command post's)."""
    if name == "accept_site":
        return await ns.accept()
    if name == "dismiss_site":
        return ns.dismiss()
    raise KeyError(name)
