"""Scenario files (TOML) → a validated, typed, frozen configuration.

Every bad value is reported with its key path and the reason (``team[1].vehicles[2].sysid: 2 is already
used by team[0]``), all of them at once; unknown keys are errors, never silently ignored. The file format
is documented in ``docs/scenario.md``.
"""

from __future__ import annotations

import enum
import ipaddress
import math
import re
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from aoa_rescue.endpoints import parse_endpoint
from aoa_rescue.errors import EndpointError, ScenarioError
from aoa_rescue.report import key_variable
from aoa_rescue.science.nearfield import RangeSpan

__all__ = [
    "Autopilot",
    "BusConfig",
    "FormationKind",
    "Landing",
    "LatLon",
    "Role",
    "SafetyConfig",
    "Scenario",
    "SimulationConfig",
    "TakConfig",
    "TeamConfig",
    "VehicleConfig",
    "load_scenario",
    "parse_scenario",
]


class FormationKind(enum.Enum):
    """How a team's explorers fly: the paper's DRF (1 ER), TRF (2 ERs), or chosen from the ER count."""

    DRF = "drf"
    TRF = "trf"
    ISOTROPIC = "isotropic"
    AUTO = "auto"


class Role(enum.Enum):
    """A vehicle's role in its team."""

    CENTER = "center"
    EXPLORER = "explorer"


class Autopilot(enum.Enum):
    """The autopilot dialect of the mission protocol (seq 0 is home on ArduPilot, not on PX4)."""

    ARDUPILOT = "ardupilot"
    PX4 = "px4"


@dataclass(frozen=True)
class LatLon:
    """A WGS84 position, degrees."""

    lat_deg: float
    lon_deg: float


@dataclass(frozen=True)
class VehicleConfig:
    """One multirotor: its name in the team, role, MAVLink system id, link and dialect."""

    name: str
    role: Role
    sysid: int
    link: str
    autopilot: Autopilot


@dataclass(frozen=True)
class Landing:
    """How the autopilot takes off, comes home and lands (ArduCopter's parameters and defaults), so the
    schedule, the endurance check and the fake fly what a real copter flies: the recorded ArduCopter took
    18.3 s to 30 m (the climb alone: 16.0 s) and 53.6 s from its last waypoint to disarmed (a straight
    return and descent: 25 s).

    Attributes:
        takeoff_delay_s: on the ground after the take-off starts: ``MOT_SPOOL_TIME`` (0.5 s) and the throttle
            slewing to hover (``TKOFF_SLEW_TIME``), measured 2.3 s on the recording.
        rtl_loiter_s: the hover over home before descending (``RTL_LOIT_TIME``, 5000 ms).
        descent_m_s: descent speed above ``land_alt_low_m`` (``LAND_SPEED_HIGH``, 0: ``WPNAV_SPEED_DN``,
            150 cm/s).
        land_alt_low_m: below it the final descent (``LAND_ALT_LOW``, 1000 cm).
        land_speed_m_s: the final descent's speed (``LAND_SPEED``, 50 cm/s).
        disarm_after_s: touch-down to disarmed (landing detection; recorded 2.1 s).
        rtl_alt_m: RTL first climbs to this altitude when below it (``RTL_ALT``, 1500 cm) ...
        rtl_cone_slope: ... but near home no higher than this times its distance (``RTL_CONE_SLOPE``, 3;
            0: no cone).
    """

    takeoff_delay_s: float = 2.3
    rtl_loiter_s: float = 5.0
    descent_m_s: float = 1.5
    land_alt_low_m: float = 10.0
    land_speed_m_s: float = 0.5
    disarm_after_s: float = 2.0
    rtl_alt_m: float = 15.0
    rtl_cone_slope: float = 3.0


@dataclass(frozen=True)
class TeamConfig:
    """One team: its formation, the design inputs, the flight parameters and its vehicles."""

    name: str
    formation: FormationKind
    stops: int | None
    target_std_deg: float | None
    radius_m: float
    step_m: float
    dtoa_sigma_m: float
    altitude_m: float
    hover_s: float
    speed_m_s: float
    climb_rate_m_s: float
    acceptance_radius_m: float
    start_bearing_deg: float
    center: LatLon
    vehicles: tuple[VehicleConfig, ...]
    gnss_sigma_m: float = 0.0  # each reported horizontal position's error, per axis, independent per report
    clock_offset_sigma_m: float = 0.0  # each receiver's constant clock offset (as a length), per operation
    timing_sigma_ns: float = (
        0.0  # each receiver's PPS edge jitter after qErr (``science.timing``); 0: perfect
    )
    pulse_period_s: float = 1.0  # the transmitter's pulse period ([simulation].pulse_period_s)
    accel_m_s2: float = 2.5  # horizontal acceleration limit (ArduCopter WPNAV_ACCEL, 250 cm/s²)
    accel_z_m_s2: float = 1.0  # vertical acceleration limit (WPNAV_ACCEL_Z, 100 cm/s²)
    jerk_m_s3: float = 1.0  # jerk limit of the S-curve legs (WPNAV_JERK)
    stop_at_std_deg: float | None = None  # end measuring once the honest interval meets this σ
    replan_after_stops: int | None = None  # from then on, re-plan the remaining stops toward the estimate
    range_min_m: float = 50.0  # the nearest the emitter can plausibly be (horizontal, from the CR)
    range_max_m: float = 2000.0  # the farthest: the receivers' reach
    ground_height_tolerance_m: float = 10.0  # the emitter's ground height, ± this about the take-off point
    landing: Landing = Landing()  # take-off, RTL and landing as the autopilot flies them

    @property
    def range_span(self) -> RangeSpan:
        """Where the emitter can be for this team: its range span and the ground's height ± tolerance."""
        tol = self.ground_height_tolerance_m
        return RangeSpan(self.range_min_m, self.range_max_m, -tol, tol)

    @property
    def center_vehicle(self) -> VehicleConfig:
        """The team's central robot."""
        return next(v for v in self.vehicles if v.role is Role.CENTER)

    @property
    def explorers(self) -> tuple[VehicleConfig, ...]:
        """The team's explorers, in file order (ER1, ER2, …)."""
        return tuple(v for v in self.vehicles if v.role is Role.EXPLORER)

    @property
    def resolved_formation(self) -> FormationKind:
        """``auto`` resolved: DRF for one explorer, TRF for two, isotropic for more."""
        if self.formation is not FormationKind.AUTO:
            return self.formation
        n = len(self.explorers)
        return FormationKind.DRF if n == 1 else FormationKind.TRF if n == 2 else FormationKind.ISOTROPIC


@dataclass(frozen=True)
class BusConfig:
    """The MQTT broker; an empty ``broker`` means the embedded one. The password is never in the file:
    it comes from ``$AOA_MQTT_PASSWORD``."""

    broker: str
    username: str | None = None
    tls_ca_file: str | None = None
    allow_unsigned: bool = False  # accept unsigned ToA reports (off: every team needs $AOA_REPORT_KEY_<TEAM>)


@dataclass(frozen=True)
class TakConfig:
    """Where the TAK feed goes (Cursor-on-Target): ``udp://`` (multicast, e.g. ATAK's 239.2.3.1:6969, or
    unicast), ``tcp://`` or ``tls://HOST:PORT`` of a TAK server; empty: no feed. ``stale_s``: how long a
    device shows an estimate it has not heard again; ``period_s``: how often unchanged ones are re-sent.
    TLS uses a client certificate and key (PEM) and, to verify the server, a CA file."""

    url: str = ""
    stale_s: float = 120.0
    period_s: float = 10.0
    cert_file: str | None = None
    key_file: str | None = None
    ca_file: str | None = None
    interface: str | None = None  # the local address multicast leaves from (a laptop with Wi-Fi and Ethernet)


@dataclass(frozen=True)
class SafetyConfig:
    """Limits every mission is checked against before it is written or uploaded."""

    max_altitude_m: float
    geofence_radius_m: float
    min_separation_m: float
    endurance_s: float
    takeoff_tolerance_m: float = 10.0  # before arming: a vehicle's position against its planned take-off


@dataclass(frozen=True)
class SimulationConfig:
    """What the fake vehicles simulate: the emitter and the sensors."""

    emitter: LatLon | None
    pulse_period_s: float
    speedup: float
    seed: int
    noise_factor: float = 1.0  # the simulated sensors' noise in multiples of each team's dtoa_sigma_m
    nlos_fraction: float = 0.0  # the share of simulated arrivals that are non-line-of-sight (late)
    nlos_excess_m: float = 1.0  # the mean of their exponential excess delay, as a length
    agents_down: tuple[str, ...] = ()  # ``team/vehicle``: a rehearsal whose agents there never start


@dataclass(frozen=True)
class SearchConfig:
    """Where the person may be (a disk: the prior of ``dispatch`` and the search-area regions) and where a
    team may not set up (polygons of lat/lon); None: the first team's centre and reach."""

    center: LatLon | None = None
    radius_m: float | None = None
    no_go: tuple[tuple[LatLon, ...], ...] = ()


@dataclass(frozen=True)
class Scenario:
    """A whole operation: teams, broker, safety limits, simulation, and the design seed."""

    name: str
    teams: tuple[TeamConfig, ...]
    bus: BusConfig
    safety: SafetyConfig
    simulation: SimulationConfig
    seed: int
    tak: TakConfig = TakConfig()
    source_text: str = ""
    search: SearchConfig = SearchConfig()

    def all_vehicles(self) -> Iterator[tuple[TeamConfig, VehicleConfig]]:
        """Every (team, vehicle) pair."""
        for t in self.teams:
            for v in t.vehicles:
                yield t, v


_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]{0,31}$")


class _Reader:
    """Reads one TOML table, recording problems against key paths instead of raising at the first."""

    def __init__(self, problems: list[str], path: str, table: Any) -> None:
        self.problems = problems
        self.path = path
        self.ok = isinstance(table, dict)
        if not self.ok:
            self.fail(None, f"must be a table, got {type(table).__name__}")
        self.table: dict[str, Any] = table if self.ok else {}
        self.seen: set[str] = set()

    def key(self, key: str | None) -> str:
        if key is None:
            return self.path or "(top level)"
        return f"{self.path}.{key}" if self.path else key

    def fail(self, key: str | None, reason: str) -> None:
        self.problems.append(f"{self.key(key)}: {reason}")

    def raw(self, key: str, required: bool) -> Any:
        self.seen.add(key)
        if key not in self.table:
            if required:
                self.fail(key, "is required")
            return None
        return self.table[key]

    def number(
        self,
        key: str,
        default: float | None = None,
        *,
        minimum: float | None = None,
        positive: bool = False,
        maximum: float | None = None,
        required: bool = False,
    ) -> float | None:
        v = self.raw(key, required and default is None)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            self.fail(key, f"must be a finite number, got {v!r}")
            return default
        x = float(v)
        if positive and x <= 0.0:
            self.fail(key, f"must be positive, got {v!r}")
        elif minimum is not None and x < minimum:
            self.fail(key, f"must be ≥ {minimum:g}, got {v!r}")
        elif maximum is not None and x > maximum:
            self.fail(key, f"must be ≤ {maximum:g}, got {v!r}")
        return x

    def integer(
        self,
        key: str,
        default: int | None = None,
        *,
        minimum: int | None = None,
        maximum: int | None = None,
        required: bool = False,
    ) -> int | None:
        v = self.raw(key, required and default is None)
        if v is None:
            return default
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(key, f"must be an integer, got {v!r}")
            return default
        if (minimum is not None and v < minimum) or (maximum is not None and v > maximum):
            lo = "" if minimum is None else f"≥ {minimum}"
            hi = "" if maximum is None else f"≤ {maximum}"
            self.fail(key, f"must be {' and '.join(s for s in (lo, hi) if s)}, got {v}")
        return v

    def string(self, key: str, default: str | None = None, *, required: bool = False) -> str | None:
        v = self.raw(key, required and default is None)
        if v is None:
            return default
        if not isinstance(v, str):
            self.fail(key, f"must be a string, got {v!r}")
            return default
        return v

    def boolean(self, key: str, default: bool) -> bool:
        v = self.raw(key, False)
        if v is None:
            return default
        if not isinstance(v, bool):
            self.fail(key, f"must be true or false, got {v!r}")
            return default
        return v

    def choice(self, key: str, enum_type: type[enum.Enum], default: enum.Enum | None = None) -> Any:
        v = self.string(key, None if default is None else str(default.value), required=default is None)
        if v is None:
            return default
        try:
            return enum_type(v)
        except ValueError:
            allowed = ", ".join(repr(m.value) for m in enum_type)
            self.fail(key, f"must be one of {allowed}, got {v!r}")
            return default

    def sub(self, key: str, required: bool = False) -> _Reader | None:
        v = self.raw(key, required)
        return None if v is None else _Reader(self.problems, self.key(key), v)

    def array(self, key: str, required: bool = False) -> list[Any]:
        v = self.raw(key, required)
        if v is None:
            return []
        if not isinstance(v, list):
            self.fail(key, f"must be an array, got {type(v).__name__}")
            return []
        return v

    def finish(self) -> None:
        for k in sorted(set(self.table) - self.seen):
            self.fail(k, "unknown key")


def _latlon(r: _Reader | None) -> LatLon | None:
    if r is None or not r.ok:
        return None
    lat = r.number("lat_deg", required=True, minimum=-90.0, maximum=90.0)
    lon = r.number("lon_deg", required=True, minimum=-180.0, maximum=180.0)
    r.finish()
    return None if lat is None or lon is None else LatLon(lat, lon)


def _vehicle(r: _Reader, counts: dict[Role, int], team_autopilot: Autopilot) -> VehicleConfig | None:
    role = r.choice("role", Role)
    sysid = r.integer("sysid", required=True, minimum=1, maximum=255)
    link = r.string("link", required=True)
    autopilot = r.choice("autopilot", Autopilot, team_autopilot)
    if link is not None:
        try:
            parse_endpoint(link)
        except EndpointError as exc:
            r.fail("link", str(exc))
    if role is None:
        r.finish()
        return None
    counts[role] = counts.get(role, 0) + 1
    default_name = "cr" if role is Role.CENTER else f"er{counts[role]}"
    name = r.string("name", default_name)
    if name is not None and not _NAME.match(name):
        r.fail("name", f"must be 1–32 lowercase letters, digits, '-' or '_', got {name!r}")
    r.finish()
    if sysid is None or link is None or name is None:
        return None
    return VehicleConfig(name, role, sysid, link, autopilot)


def _or(value: float | None, default: float) -> float:
    """A key's value, or its default where it was invalid (the reader has recorded why)."""
    return default if value is None else value


def _team(r: _Reader, index: int, sysids: dict[int, str]) -> TeamConfig | None:
    name = r.string("name", required=True)
    if name is not None and not _NAME.match(name):
        r.fail("name", f"must be 1–32 lowercase letters, digits, '-' or '_', got {name!r}")
    formation = r.choice("formation", FormationKind, FormationKind.AUTO)
    stops = r.integer("stops", minimum=1, maximum=200)
    target = r.number("target_std_deg", positive=True)
    if (stops is None) == (target is None):
        r.fail("stops", "give exactly one of stops (K) and target_std_deg")
    radius = r.number("radius_m", required=True, positive=True)
    step = r.number("step_m", required=True, positive=True)
    sigma = r.number("dtoa_sigma_m", required=True, positive=True, maximum=1000.0)
    gnss = r.number("gnss_sigma_m", 0.0, minimum=0.0) or 0.0
    clock = r.number("clock_offset_sigma_m", 0.0, minimum=0.0) or 0.0
    timing = r.number("timing_sigma_ns", 0.0, minimum=0.0, maximum=1e6) or 0.0
    stop_at = r.number("stop_at_std_deg", positive=True)
    replan = r.integer("replan_after_stops", minimum=1, maximum=200)
    range_min = r.number("range_min_m", 50.0, positive=True, maximum=1e6) or 50.0
    range_max = r.number("range_max_m", 2000.0, positive=True, maximum=1e6) or 2000.0
    if range_max < range_min:
        r.fail("range_max_m", f"must be at least range_min_m ({range_min:g} m), got {range_max:g}")
    height_tol = r.number("ground_height_tolerance_m", 10.0, minimum=0.0, maximum=2000.0)
    altitude = r.number("altitude_m", required=True, positive=True)
    hover = r.number("hover_s", required=True, positive=True)
    speed = r.number("speed_m_s", 5.0, positive=True, maximum=30.0)
    climb = r.number("climb_rate_m_s", 2.5, positive=True, maximum=10.0)
    accept = r.number("acceptance_radius_m", 1.0, positive=True)
    accel = r.number("accel_m_s2", 2.5, positive=True, maximum=20.0) or 2.5
    accel_z = r.number("accel_z_m_s2", 1.0, positive=True, maximum=20.0) or 1.0
    jerk = r.number("jerk_m_s3", 1.0, positive=True, maximum=50.0) or 1.0
    d = Landing()
    landing = Landing(
        _or(r.number("takeoff_delay_s", d.takeoff_delay_s, minimum=0.0, maximum=60.0), d.takeoff_delay_s),
        _or(r.number("rtl_loiter_s", d.rtl_loiter_s, minimum=0.0, maximum=600.0), d.rtl_loiter_s),
        _or(r.number("descent_m_s", d.descent_m_s, positive=True, maximum=10.0), d.descent_m_s),
        _or(r.number("land_alt_low_m", d.land_alt_low_m, minimum=0.0, maximum=100.0), d.land_alt_low_m),
        _or(r.number("land_speed_m_s", d.land_speed_m_s, positive=True, maximum=5.0), d.land_speed_m_s),
        _or(r.number("disarm_after_s", d.disarm_after_s, minimum=0.0, maximum=60.0), d.disarm_after_s),
        _or(r.number("rtl_alt_m", d.rtl_alt_m, minimum=0.0, maximum=300.0), d.rtl_alt_m),
        _or(r.number("rtl_cone_slope", d.rtl_cone_slope, minimum=0.0, maximum=10.0), d.rtl_cone_slope),
    )
    bearing = r.number("start_bearing_deg", 90.0, minimum=0.0, maximum=360.0)
    autopilot = r.choice("autopilot", Autopilot, Autopilot.ARDUPILOT)
    center = _latlon(r.sub("center", required=True))
    vehicles: list[VehicleConfig] = []
    counts: dict[Role, int] = {}
    raw_vehicles = r.array("vehicles", required=True)
    for i, raw in enumerate(raw_vehicles):
        vr = _Reader(r.problems, f"{r.path}.vehicles[{i}]", raw)
        if not vr.ok:
            continue
        v = _vehicle(vr, counts, autopilot)
        if v is None:
            continue
        owner = sysids.get(v.sysid)
        if owner is not None:
            vr.fail("sysid", f"{v.sysid} is already used by {owner}")
        else:
            sysids[v.sysid] = f"team[{index}]"
        if any(o.name == v.name for o in vehicles):
            vr.fail("name", f"{v.name!r} is already used in this team")
        vehicles.append(v)
    n_center = counts.get(Role.CENTER, 0)
    n_er = counts.get(Role.EXPLORER, 0)
    if not raw_vehicles and r.raw("vehicles", False) is not None:
        r.fail("vehicles", "is empty: a team needs one vehicle with role = 'center' and its explorers")
    elif raw_vehicles and n_center != 1:
        r.fail("vehicles", f"needs exactly one vehicle with role = 'center', got {n_center}")
    need = {
        FormationKind.DRF: (1, 1),
        FormationKind.TRF: (2, 2),
        FormationKind.ISOTROPIC: (2, 8),
        FormationKind.AUTO: (1, 8),
    }
    if formation is not None and raw_vehicles:
        lo, hi = need[formation]
        if not lo <= n_er <= hi:
            want = str(lo) if lo == hi else f"{lo}–{hi}"
            r.fail("vehicles", f"formation {formation.value!r} needs {want} explorer(s), got {n_er}")
    if formation is FormationKind.DRF and stops is not None and stops < 2:
        r.fail("stops", f"the DRF needs at least 2 stops to fix a bearing, got {stops}")
    r.finish()
    if (
        name is None
        or formation is None
        or radius is None
        or step is None
        or sigma is None
        or altitude is None
        or hover is None
        or speed is None
        or climb is None
        or accept is None
        or bearing is None
        or center is None
        or not vehicles
    ):
        return None
    return TeamConfig(
        name=name,
        formation=formation,
        stops=stops,
        target_std_deg=target,
        radius_m=radius,
        step_m=step,
        dtoa_sigma_m=sigma,
        altitude_m=altitude,
        hover_s=hover,
        speed_m_s=speed,
        climb_rate_m_s=climb,
        acceptance_radius_m=accept,
        start_bearing_deg=bearing,
        center=center,
        vehicles=tuple(vehicles),
        gnss_sigma_m=gnss,
        clock_offset_sigma_m=clock,
        timing_sigma_ns=timing,
        accel_m_s2=accel,
        accel_z_m_s2=accel_z,
        jerk_m_s3=jerk,
        stop_at_std_deg=stop_at,
        replan_after_stops=replan,
        range_min_m=range_min,
        range_max_m=range_max,
        ground_height_tolerance_m=10.0 if height_tol is None else height_tol,
        landing=landing,
    )


def parse_scenario(data: dict[str, Any], source: str = "scenario", name: str = "scenario") -> Scenario:
    """Validate a parsed TOML document; raise :class:`ScenarioError` listing every problem."""
    problems: list[str] = []
    top = _Reader(problems, "", data)
    seed = top.integer("seed", 1, minimum=0)
    teams: list[TeamConfig] = []
    sysids: dict[int, str] = {}
    raw_teams = top.array("team", required=True)
    if not raw_teams and "team" in data:
        top.fail("team", "needs at least one [[team]]")
    for i, raw in enumerate(raw_teams):
        tr = _Reader(problems, f"team[{i}]", raw)
        if tr.ok:
            t = _team(tr, i, sysids)
            if t is not None:
                if any(o.name == t.name for o in teams):
                    tr.fail("name", f"{t.name!r} is already used by another team")
                teams.append(t)
    variables: dict[str, str] = {}
    for i, t in enumerate(teams):
        other = variables.setdefault(key_variable(t.name), t.name)
        if other != t.name:
            problems.append(
                f"team[{i}].name: {t.name!r} and {other!r} would share the key ${key_variable(t.name)}"
            )
    bus_r = top.sub("bus")
    broker, username, ca_file, unsigned = "", None, None, False
    if bus_r is not None:
        broker = bus_r.string("broker", "") or ""
        unsigned = bus_r.boolean("allow_unsigned", False)
        username = bus_r.string("username")
        ca_file = bus_r.string("tls_ca_file")
        if (username or ca_file) and not broker:
            bus_r.fail(
                "username" if username else "tls_ca_file",
                "needs a named broker (the embedded one is anonymous)",
            )
        if broker and not re.match(r"^mqtts?://[^\s/:]+(:\d{1,5})?/?$", broker):
            bus_r.fail("broker", f"must be empty (embedded broker) or mqtt://HOST[:PORT], got {broker!r}")
        bus_r.finish()
    s_r = top.sub("safety")
    if s_r is None:
        s_r = _Reader(problems, "safety", {})
    safety = SafetyConfig(
        max_altitude_m=s_r.number("max_altitude_m", 120.0, positive=True) or 120.0,
        geofence_radius_m=s_r.number("geofence_radius_m", 500.0, positive=True) or 500.0,
        min_separation_m=s_r.number("min_separation_m", 5.0, minimum=0.0) or 0.0,
        endurance_s=s_r.number("endurance_s", 1200.0, positive=True) or 1200.0,
        takeoff_tolerance_m=s_r.number("takeoff_tolerance_m", 10.0, positive=True) or 10.0,
    )
    s_r.finish()
    sim_r = top.sub("simulation")
    if sim_r is None:
        sim_r = _Reader(problems, "simulation", {})
    emitter = _latlon(sim_r.sub("emitter"))
    for old, new in (
        ("toa_sigma_m", "team[].dtoa_sigma_m (each robot's ToA error is dtoa_sigma_m / √2)"),
        ("gnss_sigma_m", "team[].gnss_sigma_m"),
        ("clock_offset_sigma_m", "team[].clock_offset_sigma_m"),
    ):
        if sim_r.raw(old, False) is not None:
            sim_r.fail(
                old, f"moved to {new}: one noise model serves the design, the simulation and the fusion"
            )
    simulation = SimulationConfig(
        emitter=emitter,
        pulse_period_s=sim_r.number("pulse_period_s", 1.0, minimum=0.01, maximum=3600.0) or 1.0,
        speedup=sim_r.number("speedup", 1.0, positive=True, maximum=1000.0) or 1.0,
        seed=sim_r.integer("seed", 1, minimum=0) or 0,
        noise_factor=sim_r.number("noise_factor", 1.0, positive=True, maximum=10.0) or 1.0,
        nlos_fraction=sim_r.number("nlos_fraction", 0.0, minimum=0.0, maximum=0.9) or 0.0,
        nlos_excess_m=sim_r.number("nlos_excess_m", 1.0, positive=True, maximum=1000.0) or 1.0,
        agents_down=_agents_down(sim_r, teams),
    )
    sim_r.finish()
    tak = _tak(top.sub("tak"))
    search = _search(top.sub("search"))
    top.finish()
    if problems:
        raise ScenarioError(source, problems)
    return Scenario(
        name=name,
        teams=tuple(replace(t, pulse_period_s=simulation.pulse_period_s) for t in teams),
        bus=BusConfig(broker, username, ca_file, unsigned),
        safety=safety,
        simulation=simulation,
        tak=tak,
        search=search,
        seed=seed if seed is not None else 1,
    )


def _search(r: _Reader | None) -> SearchConfig:
    """``[search]``: ``center``, ``radius_m`` and ``no_go`` (an array of polygons, each an array of at
    least three ``[lat_deg, lon_deg]``)."""
    if r is None:
        return SearchConfig()
    center = _latlon(r.sub("center"))
    radius = r.number("radius_m", positive=True, maximum=1e6)
    polygons = []
    for i, poly in enumerate(r.array("no_go")):
        ok = isinstance(poly, list) and len(poly) >= 3
        pts = []
        for p in poly if ok else []:
            if not (
                isinstance(p, list)
                and len(p) == 2
                and all(isinstance(v, int | float) and math.isfinite(v) for v in p)
                and -90 <= p[0] <= 90
                and -180 <= p[1] <= 180
            ):
                ok = False
                break
            pts.append(LatLon(float(p[0]), float(p[1])))
        if not ok:
            r.fail(f"no_go[{i}]", "must be an array of at least three [lat_deg, lon_deg] points")
        else:
            polygons.append(tuple(pts))
    r.finish()
    return SearchConfig(center, radius, tuple(polygons))


def _agents_down(r: _Reader, teams: list[TeamConfig]) -> tuple[str, ...]:
    """``[simulation].agents_down``: vehicles (``team/vehicle``) whose simulated agents never start."""
    known = {f"{t.name}/{v.name}" for t in teams for v in t.vehicles}
    out = []
    for label in r.array("agents_down"):
        if not isinstance(label, str) or label not in known:
            r.fail("agents_down", f"{label!r} is not a vehicle of the scenario ({', '.join(sorted(known))})")
        else:
            out.append(label)
    return tuple(out)


def _tak(r: _Reader | None) -> TakConfig:
    if r is None:
        return TakConfig()
    url = r.string("url", "") or ""
    stale = r.number("stale_s", 120.0, positive=True) or 120.0
    period = r.number("period_s", 10.0, positive=True) or 10.0
    cert, key, ca = r.string("cert_file"), r.string("key_file"), r.string("ca_file")
    interface = r.string("interface")
    if interface is not None:
        try:
            ipaddress.IPv4Address(interface)
        except ValueError:
            r.fail("interface", f"must be the IPv4 address of a local interface, got {interface!r}")
    if url and not re.match(r"^(udp|tcp|tls)://[^\s/]+:\d{1,5}/?$", url):
        r.fail("url", f"must be udp://HOST:PORT, tcp://HOST:PORT or tls://HOST:PORT, got {url!r}")
    if url.startswith("tls://") and not cert:
        r.fail("cert_file", "a tls:// TAK server needs the client certificate (PEM)")
    if period >= stale:
        r.fail("period_s", f"must be shorter than stale_s ({stale:g} s), or devices drop live estimates")
    for k, v in (("cert_file", cert), ("key_file", key), ("ca_file", ca)):
        if v and not url.startswith("tls://"):
            r.fail(k, "only a tls:// TAK server uses it")
    r.finish()
    return TakConfig(url, stale, period, cert, key, ca, interface)


@contextmanager
def _reading(path: Path) -> Iterator[None]:
    try:
        yield
    except FileNotFoundError:
        raise ScenarioError(str(path), ["file not found"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(str(path), [f"not valid TOML: {exc}"]) from None
    except UnicodeDecodeError:
        raise ScenarioError(str(path), ["not a UTF-8 text file"]) from None
    except IsADirectoryError:
        raise ScenarioError(str(path), ["is a directory, not a scenario file"]) from None
    except PermissionError:
        raise ScenarioError(str(path), ["cannot be read (permission denied)"]) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raise :class:`ScenarioError` listing every problem."""
    p = Path(path)
    with _reading(p):
        text = p.read_text(encoding="utf-8")
        data = tomllib.loads(text)
    return replace(parse_scenario(data, source=str(p), name=p.stem), source_text=text)
