"""How a fake vehicle is set up, the clock a fleet of them shares, and what its position listeners get."""

from __future__ import annotations

from dataclasses import dataclass, field

from aoa_rescue.plan.scenario import Autopilot, Landing

__all__ = ["FakeVehicleConfig", "Position", "SimClock"]


class SimClock:
    """One simulated clock for a fleet of fake vehicles, stepped by the fleet: ``rate`` × the loop time
    elapsed, but at most ``max_tick_s`` simulated seconds a tick, so a starved event loop slows the whole
    simulation down (every vehicle alike) instead of letting a vehicle fly through a hover between two
    position reports. ``rate`` starts at ``speedup`` and the fleet's pacer lowers it while the machine
    cannot keep up (``simulation.pace``). Its time is also the vehicles' GNSS time (``utc_epoch_s`` +
    simulated seconds)."""

    def __init__(self, speedup: float, utc_epoch_s: float, max_tick_s: float = 1.0) -> None:
        self.speedup, self.utc_epoch_s, self.max_tick_s = speedup, utc_epoch_s, max_tick_s
        self.rate = speedup  # simulated seconds per loop second now (≤ speedup)
        self.t_s = 0.0

    def advance(self, loop_dt_s: float) -> float:
        """Step by the loop time elapsed; return the simulated seconds stepped."""
        dt = min(max(loop_dt_s, 0.0) * self.rate, self.max_tick_s)
        self.t_s += dt
        return dt

    @property
    def unix_s(self) -> float:
        """The simulated GNSS time now."""
        return self.utc_epoch_s + self.t_s


@dataclass(frozen=True)
class FakeVehicleConfig:
    """How one fake vehicle is set up (``aoa-rescue fake-vehicle`` flags)."""

    sysid: int
    link: str  # udpin:HOST:PORT (listen for the ground station) or udpout:HOST:PORT (write to it)
    home_lat_deg: float
    home_lon_deg: float
    autopilot: Autopilot = Autopilot.ARDUPILOT
    home_alt_amsl_m: float = 0.0  # the home altitude HOME_POSITION and ArduPilot's seq 0 give
    speedup: float = 1.0
    loss: float = 0.0
    seed: int = 0
    signing_key: bytes | None = None
    ready_after_s: float | None = None  # None: 2.4 s for ArduPilot (as observed), 0 for PX4
    speed_m_s: float = 5.0
    climb_rate_m_s: float = 2.5
    accel_m_s2: float = 2.5
    accel_z_m_s2: float = 1.0
    jerk_m_s3: float = 1.0
    endurance_s: float = 1200.0
    landing: Landing = field(default_factory=Landing)  # take-off, RTL and landing (ArduCopter's defaults)
    epoch_s: float | None = None  # loop time of simulated t = 0, shared by a fleet's vehicles
    utc_epoch_s: float | None = None  # GNSS (Unix) time at epoch_s: a fleet shares one simulated GNSS clock
    clock: SimClock | None = (
        None  # a fleet's shared clock: the fleet steps the physics (``FakeVehicle.step``)
    )


@dataclass(frozen=True)
class Position:
    """What a position listener gets: where the vehicle is, when (simulated seconds), and its hover state."""

    t_sim_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    hovering_seq: int | None
    hover_since_s: float | None = None  # simulated time the current hold began (a step can start mid-leg)
