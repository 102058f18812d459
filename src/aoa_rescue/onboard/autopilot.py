"""The agent's side of its own autopilot: a MAVLink component of its own (the vehicle's system id,
component 191 ``MAV_COMP_ID_ONBOARD_COMPUTER``, heartbeat 1 Hz as ``MAV_TYPE_ONBOARD_CONTROLLER``) that
asks for GLOBAL_POSITION_INT (20 Hz), SYSTEM_TIME and MISSION_CURRENT; keeps the position track, the GNSS
time pairing and the flight mode; and downloads the mission whenever the autopilot's changes, to learn
its stops (the hover waypoints, in order; the CR's one is stop 0)."""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable

from aoa_rescue.aio import cancel_and_wait
from aoa_rescue.link.commands import VehicleControl, mode_name
from aoa_rescue.link.errors import LinkError
from aoa_rescue.link.mission import MissionClient
from aoa_rescue.link.transport import MavEndpoint, Message
from aoa_rescue.onboard.stops import MissionCopy, StopFinder
from aoa_rescue.onboard.track import PositionTrack, Sample, TimeBase
from aoa_rescue.plan.missions.items import MavCmd, MissionItem, stops_fingerprint
from aoa_rescue.plan.scenario import VehicleConfig

__all__ = ["COMPID", "TIME_LOST_S", "Autopilot"]

log = logging.getLogger(__name__)

COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
MAV_TYPE_ONBOARD_CONTROLLER = 18
POSITION_HZ = 20.0
TIME_LOST_S = 5.0  # no SYSTEM_TIME with GNSS time for this long: the time source has failed
MAV_SEVERITY_WARNING = 4


class Autopilot:
    """What the agent knows of its autopilot (module docstring). ``link`` is set once the endpoint is
    open; ``on_position`` runs after each new position sample; ``health`` is the agent's status fields
    (the downloaded mission's fingerprint goes in as ``mission``)."""

    def __init__(
        self,
        vehicle: VehicleConfig,
        radius_m: float,
        health: dict[str, str],
        on_position: Callable[[], None],
    ) -> None:
        self.vehicle, self.health, self.on_position = vehicle, health, on_position
        self.track = PositionTrack()
        self.time = TimeBase()
        self.link: MavEndpoint | None = None
        self.mission: MissionCopy | None = None
        self.current_seq: int | None = None
        self.mission_total: int | None = None  # as MISSION_CURRENT counts it (ArduPilot: without home)
        self.mode: str | None = None  # the flight mode (HEARTBEAT), None until heard
        self.downloading = False
        self.last_time_s = -math.inf  # loop time of the last SYSTEM_TIME with GNSS time
        self.stops = StopFinder(radius_m, self._refresh)
        self._side: set[asyncio.Task[None]] = set()  # mission downloads, kept and watched

    def not_ready(self) -> str | None:
        """Why this side cannot measure yet (None: it can): the mission as the autopilot counts it, GNSS
        time and a position sample."""
        m = self.mission
        if m is None or self.mission_total != self.counted(m.items) or self.downloading:
            return "no mission downloaded"
        if not m.stops:
            return "its mission has no stops (not uploaded yet?)"
        if not self.time.valid:
            return "no GNSS time"
        if self.track.newest_ms is None:
            return "no position"
        return None

    def steady_stop(self, where: Sample) -> int | None:
        """The stop this sample hovers steadily at, or None (``StopFinder.stop``)."""
        return self.stops.stop(where, self.mission, self.current_seq, self.mode)

    def time_lost(self) -> bool:
        """GNSS time came over the link, then stopped for ``TIME_LOST_S``: the pairing is stale."""
        if not math.isfinite(self.last_time_s):
            return False
        return asyncio.get_running_loop().time() - self.last_time_s >= TIME_LOST_S

    def time_state(self) -> str:
        """The time source's health: "ok", "no GNSS time" (paired once, now stale) or "waiting"."""
        if not self.time.valid:
            return "waiting"
        fresh = math.isfinite(self.last_time_s) and not self.time_lost()
        return "ok" if fresh else "no GNSS time"

    def gnss_now(self) -> float | None:
        """GNSS time of the newest position sample (None before GNSS time and a position)."""
        newest = self.track.newest_ms
        return self.time.unix_s(newest) if self.time.valid and newest is not None else None

    async def close(self) -> None:
        """Cancel the downloads still running."""
        await cancel_and_wait(list(self._side))

    # --- what the agent sends ------------------------------------------------------------------------

    async def heartbeat(self) -> None:
        """1 Hz heartbeats; every 5th asks again for the streams (a reboot forgets them). Until cancelled."""
        assert self.link is not None
        beats = 0
        while True:
            self.link.send(self.link.mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 4))
            if beats % 5 == 0:
                self.request_streams()
            beats += 1
            await asyncio.sleep(1.0)

    def request_streams(self) -> None:
        """Ask for the telemetry and for GLOBAL_POSITION_INT and SYSTEM_TIME at our rates."""
        assert self.link is not None
        VehicleControl(self.link, self.vehicle.sysid, self.vehicle.autopilot).request_telemetry()
        self._ask(33, 1.0 / POSITION_HZ)
        self._ask(2, 1.0)

    def _ask(self, msg_id: int, period_s: float) -> None:
        assert self.link is not None
        sysid = self.vehicle.sysid
        self.link.send(
            self.link.mav.command_long_encode(sysid, 1, 511, 0, msg_id, period_s * 1e6, 0, 0, 0, 0, 0), sysid
        )

    def statustext(self, text: str, severity: int = MAV_SEVERITY_WARNING) -> None:
        """A STATUSTEXT from the agent (the autopilot routes it to the ground station)."""
        if self.link is not None:
            self.link.send(
                self.link.mav.statustext_encode(severity, f"AOA {self.vehicle.name}: {text}"[:50].encode())
            )

    # --- what the autopilot says ---------------------------------------------------------------------

    def on_message(self, msg: Message) -> None:
        """One message from the link: only the autopilot's own (component 1) is read."""
        if msg.get_srcSystem() != self.vehicle.sysid or msg.get_srcComponent() != 1:
            return
        t = msg.get_type()
        if t == "SYSTEM_TIME":
            self._system_time(msg)
        elif t == "GLOBAL_POSITION_INT":
            if (int(msg.lat), int(msg.lon)) == (0, 0):
                return  # no position estimate yet
            self.track.add(
                Sample(
                    int(msg.time_boot_ms),
                    msg.lat / 1e7,
                    msg.lon / 1e7,
                    msg.relative_alt / 1000.0,
                    msg.vx / 100.0,
                    msg.vy / 100.0,
                    msg.vz / 100.0,
                )
            )
            self.on_position()
        elif t == "HEARTBEAT":
            self.mode = mode_name(self.vehicle.autopilot, int(msg.custom_mode))
        elif t == "MISSION_CURRENT":
            self.current_seq = int(msg.seq)
            total = int(msg.total)
            if (self.mission is None or total != self.mission_total) and not self.downloading:
                self.mission_total = total
                self.downloading = True
                self.download_later()

    def _system_time(self, msg: Message) -> None:
        if int(msg.time_unix_usec) > 0:
            self.last_time_s = asyncio.get_running_loop().time()
        resets = self.time.resets
        self.time.update(int(msg.time_unix_usec), int(msg.time_boot_ms))
        if self.time.resets != resets:
            log.warning(
                "GNSS time jumped by %+.3f s (GPS time reacquired, or the autopilot rebooted): a new time "
                "pairing; arrivals while it was unconfirmed were not stamped",
                self.time.last_jump_s,
            )

    # --- the mission ---------------------------------------------------------------------------------

    def counted(self, items: list[MissionItem]) -> int:
        """The mission's length as the autopilot's MISSION_CURRENT counts it: ArduPilot leaves its home
        item out (``GCS_MAVLINK::send_mission_current``; a recorded 6-item upload reads ``total: 5``),
        PX4 has none. Compared with our own count, every MISSION_CURRENT would start a download."""
        return max(len(items) - 1, 0) if self.vehicle.autopilot.value == "ardupilot" else len(items)

    def _refresh(self, seq: int) -> bool:
        """The stop finder's wish: hovering at item ``seq`` away from our copy; download again."""
        if self.downloading:
            return False
        self.downloading = True
        log.info("hovering at item %d away from its stored position: downloading the mission again", seq)
        self.download_later()
        return True

    def download_later(self) -> None:
        """Download the mission in a task of its own, kept and watched: a failure is logged at ERROR."""
        task = asyncio.get_running_loop().create_task(self._download(), name="mission download")
        self._side.add(task)
        task.add_done_callback(self._side_ended)

    def _side_ended(self, task: asyncio.Task[None]) -> None:
        self._side.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("%s failed", task.get_name(), exc_info=task.exception())

    async def _download(self) -> None:
        """The mission from the autopilot: its hover waypoints (hold > 0), in order, are the stops."""
        assert self.link is not None
        try:
            items = await MissionClient(self.link).download(self.vehicle.sysid)
        except LinkError as exc:
            log.warning("mission download failed: %s", exc)
            self.mission_total = None
            return
        finally:
            self.downloading = False
        stops: dict[int, int] = {}
        for seq, it in enumerate(items):
            if seq == 0 and self.vehicle.autopilot.value == "ardupilot":
                continue  # home
            if it.command == MavCmd.NAV_WAYPOINT and it.param1 > 0:
                stops[seq] = len(stops)
        self.health["mission"] = stops_fingerprint([(items[q].lat_e7, items[q].lon_e7) for q in stops])
        if self.vehicle.role.value == "center":
            stops = dict.fromkeys(stops, 0)
        self.mission = MissionCopy(stops, items)
        self.mission_total = self.counted(items)
        log.info("mission of %d items, %d stops", len(items), len(set(stops.values())))
