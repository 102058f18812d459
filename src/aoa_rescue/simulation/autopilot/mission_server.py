"""The fake vehicle's side of the mission protocol, in either dialect.

ArduPilot (as observed on ArduCopter SITL): refuses uploads with NO_SPACE until it is
ready (~2.4 s after boot); requests items with the legacy MISSION_REQUEST; stores seq 0 as home and
answers a download with the actual home at seq 0; keeps of each item only what AP_Mission stores
(``autopilot.storage``: a waypoint's hold in whole seconds and nothing else of params 2–4, frames as
their non-INT variants, 0 for commands without a position), and flies what it kept. PX4: MISSION_REQUEST_INT, no home item, frames as uploaded.
The vehicle drives an upload: it re-requests the awaited item ``rerequest_s`` after its last request and
cancels the transfer when no item came for ``upload_timeout_s``: ArduPilot 1 s and 8 s
(``MissionItemProtocol``: ``wp_recv_timeout_ms``, ``upload_timeout_ms``), PX4 0.25 s and 5 s
(``MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT``, ``…_PROTOCOL_TIMEOUT_DEFAULT``). An item out of turn: ArduPilot
answers MISSION_ACK INVALID_SEQUENCE and keeps the transfer; PX4 ignores it. An item after the transfer:
ArduPilot answers MAV_MISSION_ERROR (not receiving); PX4 repeats ACCEPTED for the last item, ERROR otherwise.
ArduPilot refuses a download while it receives (MAV_MISSION_DENIED, as recorded).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from aoa_rescue.link.codec import encode_item, item_of
from aoa_rescue.link.errors import MavMissionResult
from aoa_rescue.link.transport import Message
from aoa_rescue.plan.missions.items import FLOAT_FRAME, Frame, MavCmd, MissionItem
from aoa_rescue.plan.scenario import Autopilot
from aoa_rescue.simulation.autopilot.storage import kept_item

__all__ = ["MissionServer"]

log = logging.getLogger(__name__)

CAPACITY = 700
_POSITION_FRAMES = {
    int(Frame.GLOBAL),
    int(Frame.GLOBAL_RELATIVE_ALT),
    int(Frame.GLOBAL_INT),
    int(Frame.GLOBAL_RELATIVE_ALT_INT),
}
_POSITION_CMDS = {int(MavCmd.NAV_WAYPOINT), int(MavCmd.NAV_TAKEOFF), int(MavCmd.NAV_LAND)}


@dataclass
class _Upload:
    partner: tuple[int, int]
    count: int
    items: list[MissionItem]
    task: asyncio.Task[None] | None = None
    current: int | None = None  # the seq uploaded with current = 1 (PX4 continues from it)
    requested_at: float = 0.0  # loop time of the last request sent
    received_at: float = 0.0  # loop time of the last item accepted (or of the MISSION_COUNT)


class MissionServer:
    """Holds the mission and answers the protocol; ``send(msg, to_sysid)`` is the vehicle's sender."""

    def __init__(
        self,
        send: Callable[[Message, int], None],
        mav: Any,
        autopilot: Autopilot,
        home: Callable[[], MissionItem],
        on_loaded: Callable[[list[MissionItem], int | None], None],
        ready_at_s: float = 0.0,
    ) -> None:
        self.send = send
        self.mav: Any = mav
        self.autopilot = autopilot
        self.home = home
        self.on_loaded = on_loaded
        self.ready_at_s = ready_at_s
        ardupilot = autopilot is Autopilot.ARDUPILOT
        self.rerequest_s = 1.0 if ardupilot else 0.25
        self.upload_timeout_s = 8.0 if ardupilot else 5.0
        self.items: list[MissionItem] = []
        self._upload: _Upload | None = None
        self._last_done: tuple[tuple[int, int], int] | None = None
        self._int_partners: set[tuple[int, int]] = set()
        self._nagged = False

    @property
    def ardupilot(self) -> bool:
        """True for the ArduPilot dialect."""
        return self.autopilot is Autopilot.ARDUPILOT

    def handle(self, msg: Message) -> bool:
        """Answer one mission-protocol message; False if it is not one."""
        t = msg.get_type()
        if getattr(msg, "mission_type", 0) != 0 and t.startswith("MISSION_") and t != "MISSION_ACK":
            self._ack(msg, MavMissionResult.UNSUPPORTED, getattr(msg, "mission_type", 0))
            return True
        handler = {
            "MISSION_COUNT": self._on_count,
            "MISSION_ITEM_INT": self._on_item,
            "MISSION_ITEM": self._on_item,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_request,
            "MISSION_REQUEST": self._on_request,
            "MISSION_CLEAR_ALL": self._on_clear,
            "MISSION_ACK": self._on_ack,
        }.get(t)
        if handler is None:
            return False
        handler(msg)
        return True

    # --- helpers -------------------------------------------------------------------------------------

    def _ack(self, msg: Message, result: int, mission_type: int = 0) -> None:
        self.send(
            self.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type),
            msg.get_srcSystem(),
        )

    def _request(self, partner: tuple[int, int], seq: int) -> None:
        legacy = self.ardupilot and partner not in self._int_partners
        enc = self.mav.mission_request_encode if legacy else self.mav.mission_request_int_encode
        self.send(enc(partner[0], partner[1], seq, 0), partner[0])
        if self._upload is not None:
            self._upload.requested_at = asyncio.get_running_loop().time()

    def close(self) -> None:
        """Stop serving: an upload in progress is abandoned (its re-request task ends)."""
        self._cancel_upload()

    def _cancel_upload(self) -> None:
        if self._upload is not None and self._upload.task is not None:
            self._upload.task.cancel()
        self._upload = None

    def _on_ack(self, msg: Message) -> None:
        """A GCS that refuses the legacy MISSION_REQUEST (MAVSDK does) gets MISSION_REQUEST_INT from now on."""
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        up = self._upload
        refused = up is not None and up.partner == partner and int(msg.type) == MavMissionResult.UNSUPPORTED
        if refused and self.ardupilot and partner not in self._int_partners and up is not None:
            self._int_partners.add(partner)
            self._request(partner, len(up.items))

    # --- upload --------------------------------------------------------------------------------------

    def _on_count(self, msg: Message) -> None:
        loop = asyncio.get_running_loop()
        if self.ardupilot and loop.time() < self.ready_at_s:
            self._ack(msg, MavMissionResult.NO_SPACE)
            return
        count = int(msg.count)
        if count > CAPACITY:
            self._ack(msg, MavMissionResult.NO_SPACE)
            return
        self._cancel_upload()
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        if count == 0:
            self._store([])
            self._ack(msg, MavMissionResult.ACCEPTED)
            return
        up = _Upload(partner, count, [], received_at=loop.time())
        self._upload = up
        up.task = loop.create_task(self._drive(up), name=f"mission upload from {partner}")
        self._request(partner, 0)

    async def _drive(self, up: _Upload) -> None:
        """Re-request the awaited item ``rerequest_s`` after the last request; cancel the transfer when no
        item came for ``upload_timeout_s``."""
        loop = asyncio.get_running_loop()
        while self._upload is up:
            await asyncio.sleep(max(0.0, up.requested_at + self.rerequest_s - loop.time()))
            if self._upload is not up:
                return
            if loop.time() - up.received_at > self.upload_timeout_s:
                self.send(
                    self.mav.mission_ack_encode(
                        up.partner[0], up.partner[1], MavMissionResult.OPERATION_CANCELLED, 0
                    ),
                    up.partner[0],
                )
                self._upload = None
                return
            if loop.time() >= up.requested_at + self.rerequest_s:
                self._request(up.partner, len(up.items))

    def _on_item(self, msg: Message) -> None:
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        seq = int(msg.seq)
        up = self._upload
        if up is None or up.partner != partner:  # not receiving from this sender
            repeat = not self.ardupilot and self._last_done == (partner, seq)  # PX4: its final ACK was lost
            self._ack(msg, MavMissionResult.ACCEPTED if repeat else MavMissionResult.ERROR)
            return
        if seq != len(up.items):  # out of turn: ArduPilot says so and keeps the transfer, PX4 ignores it
            if self.ardupilot:
                self._ack(msg, MavMissionResult.INVALID_SEQUENCE)
            return
        frame, cmd = int(msg.frame), int(msg.command)
        if (cmd in _POSITION_CMDS and frame not in _POSITION_FRAMES) or frame not in _POSITION_FRAMES | {2}:
            self._cancel_upload()
            self._ack(msg, MavMissionResult.UNSUPPORTED_FRAME)
            return
        up.items.append(kept_item(item_of(msg), self.autopilot))  # only what the autopilot keeps
        if int(msg.current) == 1 and not self.ardupilot:
            up.current = seq
        up.received_at = asyncio.get_running_loop().time()
        if len(up.items) < up.count:
            self._request(partner, len(up.items))
            return
        self._cancel_upload()
        self._last_done = (partner, seq)
        self._store(up.items, up.current)
        self._ack(msg, MavMissionResult.ACCEPTED)

    def _store(self, items: list[MissionItem], current: int | None = None) -> None:
        """Keep the mission whole once the upload is complete (PX4 writes into its inactive slot and
        switches then; ArduPilot writes each item as it arrives, which this fake does not model)."""
        self.items = list(items)
        log.debug("mission of %d items stored", len(items))
        self.on_loaded(self.items, current)

    def _on_clear(self, msg: Message) -> None:
        self._cancel_upload()
        self._store([])
        self._ack(msg, MavMissionResult.ACCEPTED)

    # --- download ------------------------------------------------------------------------------------

    def _receiving(self, msg: Message) -> bool:
        """ArduPilot refuses a download while an upload is in progress (recorded: MAV_MISSION_DENIED)."""
        if self.ardupilot and self._upload is not None:
            self._ack(msg, MavMissionResult.DENIED)
            return True
        return False

    def _on_request_list(self, msg: Message) -> None:
        if self._receiving(msg):
            return
        self.send(
            self.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), len(self.items), 0),
            msg.get_srcSystem(),
        )

    def _stored(self, seq: int) -> MissionItem:
        it = self.items[seq]
        if not self.ardupilot:
            return it
        if seq == 0:
            return self.home()
        frame = FLOAT_FRAME.get(int(it.frame), int(it.frame)) if it.command in _POSITION_CMDS else 0
        return replace(it, frame=frame)

    def _on_request(self, msg: Message) -> None:
        if self._receiving(msg):
            return
        seq = int(msg.seq)
        if not 0 <= seq < len(self.items):
            self._ack(msg, MavMissionResult.INVALID_SEQUENCE)
            return
        it = self._stored(seq)
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        current = not self.ardupilot and seq == 0  # ArduCopter gives every item back with current 0
        if self.ardupilot and msg.get_type() == "MISSION_REQUEST":  # legacy: float degrees, and a nag
            self.send(encode_item(self.mav, partner, seq, current, it, legacy=True), msg.get_srcSystem())
            self._nag(msg)
            return
        self.send(encode_item(self.mav, partner, seq, current, it), msg.get_srcSystem())

    def _nag(self, msg: Message) -> None:
        """ArduPilot's STATUSTEXT on the first legacy MISSION_REQUEST (recorded: once for nine)."""
        if not self._nagged:
            self._nagged = True
            self.send(
                self.mav.statustext_encode(4, b"got MISSION_REQUEST; use MISSION_REQUEST_INT!"),
                msg.get_srcSystem(),
            )
