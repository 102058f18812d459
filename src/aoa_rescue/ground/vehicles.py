"""Each vehicle as the ground hears it: the state its telemetry says (:class:`VehicleState`), and the
telemetry handler that keeps it, says when a vehicle falls silent or does not send what was asked of it,
and passes on the events the in-flight decisions act on (a mission item reached, the mission's state)."""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from aoa_rescue.aio import LoopLag
from aoa_rescue.gnsstime import GnssTime
from aoa_rescue.ground.events import EventLog
from aoa_rescue.link.commands import MissionState, VehicleControl, mode_name, statustext
from aoa_rescue.link.health import TELEMETRY, Readiness
from aoa_rescue.link.transport import MavEndpoint, Message
from aoa_rescue.plan.missions.items import Mission
from aoa_rescue.plan.missions.verify import unchecked_firmware
from aoa_rescue.plan.scenario import Autopilot

__all__ = ["LANDED_ALT_M", "LOST_AFTER_S", "TELEMETRY_CHECK_S", "Telemetry", "VehicleState", "mode_name"]

LOST_AFTER_S = 1.5  # heartbeats come every 1 s: highlighted within two periods of the last one …
LOST_CAP_S = 6.0  # … or later on a jittery link (``VehicleState.lost_after_s``), never later than this
STALL_S = 1.0  # the telemetry check (every 0.5 s) came this late: the ground itself was starved
TELEMETRY_CHECK_S = 5.0  # after asking a vehicle for its telemetry, say what has not arrived by then
LANDED_ALT_M = 1.0  # below this (relative) altitude, disarmed, a vehicle counts as landed
TRACK_STEP_M = 1.0  # a flown track keeps a point each time the vehicle has moved this far
TRACK_MAX_POINTS = 20_000
RESTARTED = "Auto mission changed, restarted command"  # ArduCopter, after each item of an upload in AUTO
STATUSTEXT_REPEAT_S = 60.0  # the same STATUSTEXT from the same component is logged once a minute


@dataclass
class VehicleState:
    """What the ground station last heard from one vehicle."""

    mission: Mission
    last_heartbeat_s: float | None = None
    mode: str = "?"
    armed: bool = False
    alt_m: float | None = None
    battery_pct: int | None = None
    current_seq: int = 0
    mission_state: int = 0
    reached: list[int] = field(default_factory=list)
    uploaded: bool = False
    lost: bool = False
    readiness: Readiness = field(default_factory=Readiness)
    seen_s: dict[str, float] = field(default_factory=dict)  # message type → when last heard (monotonic)
    asked_s: float | None = None  # when its telemetry was last requested
    missing_said: frozenset[str] = frozenset()
    lat_deg: float | None = None
    lon_deg: float | None = None
    track: list[tuple[float, float]] = field(default_factory=list)  # (lat, lon) every TRACK_STEP_M
    terminated_at: int | None = None  # stops flown when the ground ended its measuring on the target
    gaps_s: collections.deque[float] = field(default_factory=lambda: collections.deque(maxlen=30))
    firmware: int | None = None  # AUTOPILOT_VERSION's flight_sw_version, once heard

    def lost_after_s(self) -> float:
        """Silence that counts as a lost link: two heartbeat periods, or 1.5× the longest of its last 30
        gaps when its link is that jittery (a radio's, or a loaded machine's), at most ``LOST_CAP_S``."""
        worst = max(self.gaps_s, default=0.0)
        return min(LOST_CAP_S, max(LOST_AFTER_S, 1.5 * worst))

    def moved_to(self, lat_deg: float, lon_deg: float) -> None:
        """Record a reported position; the track keeps a point every ``TRACK_STEP_M`` (thinned by half
        when it reaches ``TRACK_MAX_POINTS``, so a long flight costs bounded memory)."""
        self.lat_deg, self.lon_deg = lat_deg, lon_deg
        if self.track:
            la, lo = self.track[-1]
            dn = (lat_deg - la) * 111_195.0
            de = (lon_deg - lo) * 111_195.0 * math.cos(math.radians(la))
            if math.hypot(de, dn) < TRACK_STEP_M:
                return
        self.track.append((lat_deg, lon_deg))
        if len(self.track) > TRACK_MAX_POINTS:
            self.track = self.track[::2]

    @property
    def label(self) -> str:
        """``team/vehicle (sysid N)``."""
        return self.mission.label

    def stop(self) -> int:
        """Stops reached so far (1-based count of hover waypoints reached)."""
        stops = set(self.mission.stop_seqs())
        return sum(1 for s in set(self.reached) if s in stops)

    def landed(self) -> bool:
        """Disarmed, on the ground (relative altitude below ``LANDED_ALT_M``), mission complete."""
        return (
            not self.armed
            and self.alt_m is not None
            and self.alt_m < LANDED_ALT_M
            and self.mission_state == MissionState.COMPLETE
        )

    def silent_s(self, now_s: float) -> float | None:
        """Seconds since the last heartbeat (None: never heard)."""
        return None if self.last_heartbeat_s is None else now_s - self.last_heartbeat_s

    def explorer_done(self) -> bool:
        """An explorer has completed its last stop (reached after the hold, or moved past it)."""
        last = self.mission.stop_seqs()[-1]
        return (
            last in self.reached
            or self.mission_state == MissionState.COMPLETE
            or (self.mission_state == MissionState.ACTIVE and self.current_seq > last)
        )


class Telemetry:
    """Keeps every :class:`VehicleState` from its vehicle's messages (``handle``, a link handler) and says
    what goes wrong (``check``, called twice a second). ``on_reached(state, seq)`` follows each new
    MISSION_ITEM_REACHED, ``on_mission(state)`` each MISSION_CURRENT; ``gnss`` keeps the vehicles' GNSS
    time against ``ground_clock`` (``gnsstime``). A read-only (attached) ground only
    listens: it never asks a vehicle for telemetry."""

    def __init__(
        self,
        vehicles: dict[str, VehicleState],
        events: EventLog,
        *,
        listen_only: bool,
        on_reached: Callable[[VehicleState, int], None],
        on_mission: Callable[[VehicleState], None],
        ground_clock: Callable[[], float] = time.time,
        follow_gnss: bool = True,
        lag: LoopLag | None = None,
    ) -> None:
        self.vehicles = vehicles
        self.gnss, self.ground_clock = GnssTime(), ground_clock
        self.follow_gnss = follow_gnss  # a simulation's GNSS time is its own clock: nothing to say
        self.lag = lag or LoopLag()  # this process's own lateness: silence it could not have heard
        self.by_sysid = {v.mission.sysid: v for v in vehicles.values()}  # unique per scenario
        self.events, self.listen_only = events, listen_only
        self.on_reached, self.on_mission = on_reached, on_mission
        self.links: dict[int, MavEndpoint] = {}  # sysid → the link it is reached on
        self._all_landed_said = False
        self._said: dict[tuple[int, int, str], float] = {}  # STATUSTEXT (sysid, compid, text) → logged at
        self._checked_s = time.monotonic()  # when ``check`` last ran …
        self._stalled_s = -math.inf  # … and when it last came late (the ground's loop was starved)

    def handle(self, msg: Message) -> None:
        """One message from any link."""
        sysid = msg.get_srcSystem()
        st = self.by_sysid.get(sysid)
        if st is None:
            return
        t = msg.get_type()
        autopilot = msg.get_srcComponent() == 1
        if autopilot:
            st.seen_s[t] = time.monotonic()
            st.readiness.update(msg)
        if t == "HEARTBEAT" and autopilot:
            self._heartbeat(st, msg)
        elif t == "GLOBAL_POSITION_INT":
            st.alt_m = msg.relative_alt / 1000.0
            if msg.lat or msg.lon:  # 0,0 is "no position yet"
                st.moved_to(msg.lat / 1e7, msg.lon / 1e7)
        elif t == "SYSTEM_TIME" and autopilot and self.follow_gnss and int(msg.time_unix_usec) > 0:
            said = self.gnss.take(st.mission.sysid, int(msg.time_unix_usec) / 1e6, self.ground_clock())
            if said is not None:
                self.events.log("warning", said)
        elif t == "SYS_STATUS":
            st.battery_pct = int(msg.battery_remaining)
        elif t == "MISSION_CURRENT":
            was = st.mission_state
            st.current_seq, st.mission_state = int(msg.seq), int(msg.mission_state)
            self.on_mission(st)
            if st.mission_state == MissionState.COMPLETE and was != MissionState.COMPLETE:
                self.events.changed()
        elif t == "STATUSTEXT":  # the autopilot's (or its companion's) words: refusals, failsafes, sensors
            self._statustext(st, msg)
        elif t == "AUTOPILOT_VERSION" and autopilot and st.firmware is None:
            st.firmware = int(msg.flight_sw_version)
            if st.firmware and (warn := unchecked_firmware(st.mission.autopilot, st.firmware)) is not None:
                self.events.log("warning", f"{st.label}: {warn}")
        elif t == "MISSION_ITEM_REACHED" and int(msg.seq) not in st.reached:
            st.reached.append(int(msg.seq))
            self.on_reached(st, int(msg.seq))
            self.events.changed()

    def _heartbeat(self, st: VehicleState, msg: Message) -> None:
        first = st.last_heartbeat_s is None
        now = time.monotonic()
        if st.last_heartbeat_s is not None:
            st.gaps_s.append(now - st.last_heartbeat_s)
        if st.lost:
            silent = now - (st.last_heartbeat_s or now)
            self.events.withdraw(f"lost:{st.label}", f"heard again after {silent:.1f} s")
            st.lost = False
            first = True
        st.last_heartbeat_s = now
        if first:
            self.ask(st)
        st.mode = mode_name(st.mission.autopilot, int(msg.custom_mode))
        st.armed = bool(msg.base_mode & 128)

    def _statustext(self, st: VehicleState, msg: Message) -> None:
        text, now = statustext(msg), time.monotonic()
        key = (st.mission.sysid, msg.get_srcComponent(), text)
        if now - self._said.get(key, -math.inf) >= STATUSTEXT_REPEAT_S:  # a repeated one, once a minute
            self._said[key] = now
            expected = text == RESTARTED  # ArduCopter's answer to every upload in AUTO (our re-plans)
            level = "warning" if int(msg.severity) <= 4 and not expected else "info"
            self.events.log(level, f"{st.label}: {text}")

    def ask(self, v: VehicleState) -> None:
        """Request ``health.TELEMETRY`` of a vehicle: when first heard, after a reconnect, when it stops."""
        link = self.links.get(v.mission.sysid)
        if self.listen_only or link is None:
            return  # the driving ground station asks; a read-only console only listens
        VehicleControl(link, v.mission.sysid, v.mission.autopilot).request_telemetry()
        v.asked_s = time.monotonic()

    def check(self) -> None:
        """Log a vehicle whose heartbeats stop for longer than its link's usual gaps allow (withdrawn when
        it is back, in ``handle``), but not right after the ground itself was starved (its own loop stood
        still, so it heard nothing); say which vehicle does not send the telemetry asked of it, and ask
        again."""
        now = time.monotonic()
        if not self._all_landed_said and self.vehicles and all(v.landed() for v in self.vehicles.values()):
            self._all_landed_said = True
            n = len(self.vehicles)
            self.events.log("info", f"mission complete: all {n} vehicles landed and disarmed")
        late = now - self._checked_s > STALL_S  # this process was starved: silence it could not hear
        self._checked_s = now
        if late:
            self._stalled_s = now
        for v in self.vehicles.values():
            silent = v.silent_s(now)
            if silent is not None and v.last_heartbeat_s is not None:
                silent -= self.lag.lag_since(v.last_heartbeat_s)  # the process's lateness is not the link's
            heard_since_stall = now - self._stalled_s > v.lost_after_s()
            if silent is not None and silent > v.lost_after_s() and not v.lost and heard_since_stall:
                v.lost = True
                self.events.log(
                    "error",
                    f"{v.label}: no heartbeat for {v.silent_s(now) or 0.0:.1f} s: the link is lost (check its radio and "
                    "battery; it flies its mission, or its failsafe, on its own)",
                    key=f"lost:{v.label}",
                )
            self._check_telemetry(v, now)

    def _check_telemetry(self, v: VehicleState, now: float) -> None:
        if v.asked_s is None or v.lost or now - v.asked_s < TELEMETRY_CHECK_S:
            return
        missing = frozenset(
            name for name in TELEMETRY if now - v.seen_s.get(name, -1e9) > TELEMETRY_CHECK_S
        ) - ({"EKF_STATUS_REPORT"} if v.mission.autopilot is Autopilot.PX4 else set())
        if missing and missing != v.missing_said:
            self.events.log("warning", f"{v.label}: does not send {', '.join(sorted(missing))} (asked again)")
        elif not missing and v.missing_said:
            self.events.log("info", f"{v.label}: telemetry arriving")
        v.missing_said = missing
        if missing:
            self.ask(v)  # a reboot forgets what was asked
