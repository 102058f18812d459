"""Commands and progress: COMMAND_LONG with COMMAND_ACK, modes, arming, mission start, RTL, hold.

Starting a mission: ArduPilot GUIDED → arm → AUTO → MAV_CMD_MISSION_START; PX4 arm → MISSION_START (which
puts it in its mission mode). A refusal is a :class:`CommandError` with the MAV_RESULT.
"""

from __future__ import annotations

import asyncio
import enum
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass

from aoa_rescue.link.errors import CommandError, LinkTimeoutError, MavResult, NotReadyError
from aoa_rescue.link.health import STREAMS, TELEMETRY, Readiness
from aoa_rescue.link.policy import DEFAULT_POLICY, TransferPolicy
from aoa_rescue.link.transport import MavEndpoint, Message
from aoa_rescue.plan.scenario import Autopilot

__all__ = ["MissionState", "Progress", "VehicleControl", "command_ack", "mode_name", "statustext"]

MAV_CMD = {
    "REQUEST_MESSAGE": 512,
    "ARM_DISARM": 400,
    "DO_SET_MODE": 176,
    "MISSION_START": 300,
    "NAV_TAKEOFF": 22,
    "NAV_RETURN_TO_LAUNCH": 20,
    "NAV_LAND": 21,
    "OVERRIDE_GOTO": 252,
    "SET_MESSAGE_INTERVAL": 511,
}
AP_MODES = {"STABILIZE": 0, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9}
PX4_MODES = {"AUTO": (4, 4), "LOITER": (4, 3), "RTL": (4, 5), "LAND": (4, 6), "TAKEOFF": (4, 2)}


def mode_name(autopilot: Autopilot, custom: int) -> str:
    """The flight mode's name from a HEARTBEAT's ``custom_mode``, in the autopilot's dialect."""
    if autopilot is Autopilot.ARDUPILOT:
        return next((k for k, v in AP_MODES.items() if v == custom), str(custom))
    main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
    return next((k for k, v in PX4_MODES.items() if v == (main, sub)), f"{main}.{sub}")


class MissionState(enum.IntEnum):
    """MAVLink's MISSION_STATE, as MISSION_CURRENT reports it."""

    UNKNOWN = 0
    NO_MISSION = 1
    NOT_STARTED = 2
    ACTIVE = 3
    PAUSED = 4
    COMPLETE = 5


@dataclass(frozen=True)
class Progress:
    """One progress event: the current item (MISSION_CURRENT) or an item reached (MISSION_ITEM_REACHED)."""

    sysid: int
    kind: str  # "current" | "reached"
    seq: int
    total: int | None = None
    mission_state: int | None = None


def statustext(msg: Message) -> str:
    """A STATUSTEXT's text without its NUL padding."""
    return str(msg.text).rstrip("\x00").strip()


def _texts(q: asyncio.Queue[Message]) -> list[str]:
    """The STATUSTEXTs queued so far, in order, without repeats."""
    out: list[str] = []
    while not q.empty():
        text = statustext(q.get_nowait())
        if text and text not in out:
            out.append(text)
    return out


async def command_ack(
    link: MavEndpoint,
    sysid: int,
    compid: int,
    cmd: int,
    params: Sequence[float],
    policy: TransferPolicy,
    tries: int | None = None,
) -> Message | None:
    """The one way a COMMAND_LONG is sent: resent with an incremented confirmation every
    ``policy.timeout_s`` (an IN_PROGRESS ACK extends the wait) until a final COMMAND_ACK, which is
    returned; None after ``tries`` (default ``policy.retries``) without one."""
    loop = asyncio.get_running_loop()
    p = [float(x) for x in params] + [0.0] * (7 - len(params))

    def match(m: Message) -> bool:
        return bool(m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == sysid and m.command == cmd)

    with link.expect(match) as q:
        for confirmation in range(policy.retries if tries is None else tries):
            link.send(link.mav.command_long_encode(sysid, compid, cmd, confirmation, *p), sysid)
            deadline = loop.time() + policy.timeout_s
            while (left := deadline - loop.time()) > 0:
                try:
                    ack = await asyncio.wait_for(q.get(), left)
                except TimeoutError:
                    break
                if ack.result == MavResult.IN_PROGRESS:
                    deadline = loop.time() + policy.timeout_s
                    continue
                return ack
    return None


class VehicleControl:
    """Commands to one vehicle over a shared link."""

    def __init__(
        self,
        link: MavEndpoint,
        sysid: int,
        autopilot: Autopilot,
        *,
        compid: int = 1,
        policy: TransferPolicy = DEFAULT_POLICY,
    ) -> None:
        self.link, self.sysid, self.autopilot, self.compid, self.policy = (
            link,
            sysid,
            autopilot,
            compid,
            policy,
        )

    def _from_vehicle(self, types: tuple[str, ...]) -> object:
        return lambda m: m.get_type() in types and m.get_srcSystem() == self.sysid

    async def wait_for(self, msg_type: str, timeout_s: float) -> Message:
        """The next message of this type from the vehicle, or LinkTimeoutError."""
        with self.link.expect(lambda m: m.get_type() == msg_type and m.get_srcSystem() == self.sysid) as q:
            try:
                return await asyncio.wait_for(q.get(), timeout_s)
            except TimeoutError:
                bad = self.link.signing_hint()
                raise LinkTimeoutError("wait", self.sysid, msg_type, 1, timeout_s, bad) from None

    async def command(self, name: str, *params: float) -> None:
        """COMMAND_LONG, resent with an incremented confirmation until a COMMAND_ACK; raise unless ACCEPTED."""
        cmd = MAV_CMD[name]

        def said(m: Message) -> bool:
            return bool(m.get_type() == "STATUSTEXT" and m.get_srcSystem() == self.sysid)

        # an autopilot gives a refusal's reason as STATUSTEXT (ArduPilot: "PreArm: …"), the ACK only a code
        with self.link.expect(said) as texts:
            ack = await command_ack(self.link, self.sysid, self.compid, cmd, params, self.policy)
            if ack is not None and ack.result != MavResult.ACCEPTED:
                await asyncio.sleep(0.05)  # a STATUSTEXT sent just before the ACK may trail it
                reasons = _texts(texts)
                raise CommandError(self.sysid, f"MAV_CMD_{name}", int(ack.result), "; ".join(reasons))
        if ack is None:
            raise LinkTimeoutError(
                f"MAV_CMD_{name}",
                self.sysid,
                "COMMAND_ACK",
                self.policy.retries,
                self.policy.timeout_s,
                self.link.signing_hint(),
            )

    async def set_mode(self, mode: str) -> None:
        """Switch to a named mode (``AUTO``, ``GUIDED``, ``LOITER``, ``RTL``, ``LAND``) in the vehicle's dialect."""
        if self.autopilot is Autopilot.ARDUPILOT:
            await self.command("DO_SET_MODE", 1, AP_MODES[mode])
        else:
            main, sub = PX4_MODES[mode]
            await self.command("DO_SET_MODE", 1, main, sub)

    async def arm(self) -> None:
        """Arm the motors."""
        await self.command("ARM_DISARM", 1)

    def request_telemetry(self) -> None:
        """Ask for the messages the ground station needs (``health.TELEMETRY``): MAV_CMD_SET_MESSAGE_INTERVAL
        for each, and REQUEST_DATA_STREAM for firmware that predates it. Fire and forget: whoever needs
        them checks that they arrive and asks again (ArduCopter sends none until asked, and forgets on
        reboot)."""
        mav = self.link.mav
        for msg_id, period_s in TELEMETRY.values():
            self.link.send(
                mav.command_long_encode(
                    self.sysid,
                    self.compid,
                    MAV_CMD["SET_MESSAGE_INTERVAL"],
                    0,
                    msg_id,
                    period_s * 1e6,
                    0,
                    0,
                    0,
                    0,
                    0,
                ),
                self.sysid,
            )
        for stream, rate_hz in STREAMS.items():
            self.link.send(
                mav.request_data_stream_encode(self.sysid, self.compid, stream, rate_hz, 1), self.sysid
            )
        # AUTOPILOT_VERSION (148), once: the firmware the verify's storage rules are judged against
        self.link.send(
            mav.command_long_encode(
                self.sysid, self.compid, MAV_CMD["REQUEST_MESSAGE"], 0, 148, 0, 0, 0, 0, 0, 0
            ),
            self.sysid,
        )

    async def wait_ready(self, timeout_s: float = 90.0) -> Readiness:
        """Until the vehicle reports a position estimate, a 3D fix and passing pre-arm checks
        (``health.Readiness``), asking for its telemetry on the way; :class:`NotReadyError` naming what is
        still missing after ``timeout_s``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        state = Readiness()
        with self.link.expect(
            lambda m: m.get_srcSystem() == self.sysid and m.get_srcComponent() == self.compid
        ) as q:
            self.request_telemetry()
            asked = loop.time()
            while not state.ready:
                left = deadline - loop.time()
                try:
                    if left <= 0:
                        raise TimeoutError
                    state.update(await asyncio.wait_for(q.get(), min(left, 1.0)))
                except TimeoutError:
                    if left <= 1.0:  # the deadline itself (not "now < deadline": a clock may not move)
                        raise NotReadyError(self.sysid, timeout_s, state.missing()) from None
                if loop.time() - asked > 3.0 and (state.position is None or state.fix_type is None):
                    self.request_telemetry()  # lost, or the vehicle rebooted: ask again
                    asked = loop.time()
        return state

    async def start_mission(self, ready_timeout_s: float = 90.0) -> None:
        """Wait until ready (bounded), then take off and fly the uploaded mission."""
        await self.wait_ready(ready_timeout_s)
        if self.autopilot is Autopilot.ARDUPILOT:
            await self.set_mode("GUIDED")
            await self.arm()
            await self.set_mode("AUTO")
        else:
            await self.arm()
        await self.command("MISSION_START", 0, 0)

    async def rtl(self) -> None:
        """Return to launch."""
        await self.command("NAV_RETURN_TO_LAUNCH")

    async def hold(self) -> None:
        """Stop and hover where it is."""
        await self.set_mode("LOITER")

    async def progress(self) -> AsyncIterator[Progress]:
        """Progress events until the caller stops iterating: each item reached, and changes of current item."""
        types = ("MISSION_CURRENT", "MISSION_ITEM_REACHED")
        last: tuple[int, int] | None = None
        with self.link.expect(lambda m: m.get_type() in types and m.get_srcSystem() == self.sysid) as q:
            while True:
                m = await q.get()
                if m.get_type() == "MISSION_ITEM_REACHED":
                    yield Progress(self.sysid, "reached", int(m.seq))
                elif (int(m.seq), int(m.mission_state)) != last:
                    last = (int(m.seq), int(m.mission_state))
                    yield Progress(self.sysid, "current", int(m.seq), int(m.total), int(m.mission_state))
