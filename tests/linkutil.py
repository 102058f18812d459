"""Helpers for loopback link tests: free ports, a fake vehicle per mission, a scenario's missions."""

from __future__ import annotations

import socket
from functools import lru_cache
from pathlib import Path

from aoa_rescue.plan.missions.builder import TeamMissions, build_scenario_missions
from aoa_rescue.plan.missions.items import Mission
from aoa_rescue.plan.planning import plan_scenario
from aoa_rescue.plan.scenario import load_scenario
from aoa_rescue.simulation.autopilot.fake import FakeVehicleConfig

ROOT = Path(__file__).resolve().parents[1]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@lru_cache(maxsize=4)
def example_missions(name: str = "single-trf") -> tuple[TeamMissions, ...]:
    """The missions of an example scenario."""
    return build_scenario_missions(plan_scenario(load_scenario(ROOT / "missions" / f"{name}.toml")))


def fake_for(mission: Mission, link: str, **kw: object) -> FakeVehicleConfig:
    """A fake vehicle configuration that takes off where ``mission`` does."""
    return FakeVehicleConfig(
        sysid=mission.sysid,
        link=link,
        home_lat_deg=mission.home_lat_e7 / 1e7,
        home_lon_deg=mission.home_lon_e7 / 1e7,
        autopilot=mission.autopilot,
        **kw,
    )  # type: ignore[arg-type]
