"""Mission-protocol client: upload, download, clear, set current, verify; one transfer per key at a time.

A transfer is keyed by ``(sysid, compid, mission_type)``; replies are matched on the sender, so several
vehicles on one link transfer at the same time. The starting message is resent on timeout; during an
upload the vehicle drives the transfer (each request answered at once, our own timer only a fallback:
:class:`_ItemSender`); an upload finishes on MISSION_ACK. Numbers are in :class:`~aoa_rescue.link.policy.TransferPolicy`.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass

from aoa_rescue.link.codec import encode_item, item_of
from aoa_rescue.link.commands import command_ack
from aoa_rescue.link.errors import (
    CommandError,
    LinkError,
    LinkTimeoutError,
    MavMissionResult,
    MavResult,
    MissionAckError,
    VerifyError,
)
from aoa_rescue.link.policy import DEFAULT_POLICY, TransferPolicy
from aoa_rescue.link.transport import MavEndpoint, Message
from aoa_rescue.plan.missions.items import Mission, MissionItem, WireItem
from aoa_rescue.plan.missions.verify import download_difference
from aoa_rescue.plan.scenario import Autopilot

__all__ = ["MissionClient", "check_download"]

_REQUESTS = ("MISSION_REQUEST_INT", "MISSION_REQUEST")  # ArduPilot still sends the legacy MISSION_REQUEST


@dataclass(frozen=True)
class _Target:
    sysid: int
    compid: int
    mission_type: int


def check_download(mission: Mission, got: list[MissionItem]) -> None:
    """Raise :class:`VerifyError` unless ``got`` flies as ``mission`` (``plan.missions.verify``: as sent or
    as a vehicle is known to store it; ArduPilot's seq 0, the actual home, is not compared)."""
    wire = mission.wire_items()
    if len(got) != len(wire):
        raise VerifyError(mission.sysid, None, f"{len(got)} items, expected {len(wire)}")
    skip = 1 if mission.autopilot is Autopilot.ARDUPILOT else 0
    for w, g in list(zip(wire, got, strict=True))[skip:]:
        diff = download_difference(w.item, g)
        if diff is not None:
            raise VerifyError(mission.sysid, w.seq, diff)


DO_SET_MISSION_CURRENT = 224  # MAV_CMD_DO_SET_MISSION_CURRENT


def _resend_after_s(policy: TransferPolicy, rtt_s: float | None) -> float:
    """How long an item (or its request) may go unanswered before it goes again: four round trips as
    measured on this transfer (a smoothed mean; at least 50 ms, at most ``timeout_s``), and
    ``item_timeout_s`` before the first round trip is known."""
    if rtt_s is None:
        return policy.item_timeout_s
    return min(policy.timeout_s, max(0.05, 4.0 * rtt_s))


def _any(_msg: Message) -> bool:
    return True


class MissionClient:
    """Mission transfers over one :class:`MavEndpoint` (see the module docstring)."""

    def __init__(self, link: MavEndpoint, policy: TransferPolicy = DEFAULT_POLICY) -> None:
        self.link = link
        self.policy = policy
        self._locks: dict[_Target, asyncio.Lock] = {}

    def _lock(self, t: _Target) -> asyncio.Lock:
        return self._locks.setdefault(t, asyncio.Lock())

    def _from(self, t: _Target, types: tuple[str, ...]) -> Callable[[Message], bool]:
        me = self.link.sysid

        def match(msg: Message) -> bool:
            return (
                msg.get_type() in types
                and msg.get_srcSystem() == t.sysid
                and msg.get_srcComponent() == t.compid
                and getattr(msg, "target_system", me) in (0, me)
                and getattr(msg, "mission_type", t.mission_type) == t.mission_type
            )

        return match

    async def _exchange(
        self,
        q: asyncio.Queue[Message],
        send: Callable[[], None],
        accept: Callable[[Message], bool],
        operation: str,
        t: _Target,
        stage: str,
        timeout_s: float,
    ) -> Message:
        """Send, then wait for an accepted reply; resend on each timeout; LinkTimeoutError after all retries."""
        loop = asyncio.get_running_loop()
        for _ in range(self.policy.retries):
            send()
            deadline = loop.time() + timeout_s
            while (left := deadline - loop.time()) > 0:
                try:
                    msg = await asyncio.wait_for(q.get(), left)
                except TimeoutError:
                    break
                if accept(msg):
                    return msg
        raise LinkTimeoutError(
            operation, t.sysid, stage, self.policy.retries, timeout_s, self.link.signing_hint()
        )

    # --- upload --------------------------------------------------------------------------------------

    async def upload(
        self, sysid: int, items: list[WireItem], *, compid: int = 1, mission_type: int = 0
    ) -> None:
        """Upload wire items (already numbered in the vehicle's dialect); return on MISSION_ACK ACCEPTED."""
        t = _Target(sysid, compid, mission_type)
        async with self._lock(t):
            for attempt in range(self.policy.not_ready_retries + 1):
                try:
                    await self._upload_once(t, items)
                    return
                except MissionAckError as exc:
                    if exc.result != MavMissionResult.NO_SPACE or attempt == self.policy.not_ready_retries:
                        raise
                await asyncio.sleep(self.policy.not_ready_wait_s)

    async def _upload_once(self, t: _Target, items: list[WireItem]) -> None:
        op, n, mav = "mission upload", len(items), self.link.mav
        with self.link.expect(self._from(t, (*_REQUESTS, "MISSION_ACK"))) as q:

            def count() -> None:
                self.link.send(mav.mission_count_encode(t.sysid, t.compid, n, t.mission_type), t.sysid)

            first = await self._exchange(q, count, _any, op, t, "MISSION_COUNT", self.policy.timeout_s)
            await _ItemSender(self, t, items, q).run(first)

    # --- download ------------------------------------------------------------------------------------

    async def download(self, sysid: int, *, compid: int = 1, mission_type: int = 0) -> list[MissionItem]:
        """Read the whole mission back, in the vehicle's numbering (seq 0 first)."""
        t = _Target(sysid, compid, mission_type)
        op, mav = "mission download", self.link.mav
        async with self._lock(t):
            kinds = ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK")
            with self.link.expect(self._from(t, kinds)) as q:
                msg = await self._exchange(
                    q,
                    lambda: self.link.send(
                        mav.mission_request_list_encode(t.sysid, t.compid, t.mission_type), t.sysid
                    ),
                    lambda m: m.get_type() in ("MISSION_COUNT", "MISSION_ACK"),
                    op,
                    t,
                    "MISSION_REQUEST_LIST",
                    self.policy.timeout_s,
                )
                if msg.get_type() == "MISSION_ACK":  # ArduPilot receiving an upload: DENIED (recorded)
                    raise MissionAckError(op, sysid, int(msg.type), mission_type)
                out = await self._fetch_items(q, t, int(msg.count))
                self.link.send(
                    mav.mission_ack_encode(t.sysid, t.compid, MavMissionResult.ACCEPTED, t.mission_type),
                    t.sysid,
                )
                return [out[i] for i in range(len(out))]

    async def _fetch_items(self, q: asyncio.Queue[Message], t: _Target, count: int) -> dict[int, MissionItem]:
        """Keep ``policy.window`` requests in flight (a sliding window: each item that comes in lets the
        next request go); re-request one after :func:`_resend_after_s` without its item; give up when no
        new item came for ``retries × item_timeout_s``."""
        loop = asyncio.get_running_loop()
        mav, policy = self.link.mav, self.policy
        out: dict[int, MissionItem] = {}
        asked: dict[int, float] = {}  # seq in flight → when it was last requested
        following = iter(range(count))
        got_at = loop.time()
        rtt_s: float | None = None

        def ask(seq: int) -> None:
            self.link.send(mav.mission_request_int_encode(t.sysid, t.compid, seq, t.mission_type), t.sysid)
            asked[seq] = loop.time()

        while len(out) < count:
            while len(asked) < policy.window and (seq := next(following, None)) is not None:
                ask(seq)
            now, again_s = loop.time(), _resend_after_s(policy, rtt_s)
            for seq, at in list(asked.items()):
                if now - at >= again_s:
                    ask(seq)
            if now - got_at >= policy.retries * policy.item_timeout_s:
                raise LinkTimeoutError(
                    "mission download",
                    t.sysid,
                    f"MISSION_REQUEST_INT {min(asked)}",
                    policy.retries,
                    policy.item_timeout_s,
                    self.link.signing_hint(),
                )
            wait = min(asked.values()) + again_s - loop.time()
            try:
                m = await asyncio.wait_for(q.get(), max(wait, 1e-3))
            except TimeoutError:
                continue
            if m.get_type() == "MISSION_ACK":  # an upload from elsewhere began (DENIED), or a bad seq
                raise MissionAckError("mission download", t.sysid, int(m.type), t.mission_type)
            if m.get_type() != "MISSION_COUNT" and 0 <= int(m.seq) < count and int(m.seq) not in out:
                out[int(m.seq)] = item_of(m)
                got_at = loop.time()
                if int(m.seq) in asked:
                    rtt = got_at - asked.pop(int(m.seq))
                    rtt_s = rtt if rtt_s is None else 0.8 * rtt_s + 0.2 * rtt
        return out

    # --- clear, set current --------------------------------------------------------------------------

    async def clear(self, sysid: int, *, compid: int = 1, mission_type: int = 0) -> None:
        """MISSION_CLEAR_ALL, finished by MISSION_ACK."""
        t = _Target(sysid, compid, mission_type)
        op, mav = "mission clear", self.link.mav
        async with self._lock(t):
            with self.link.expect(self._from(t, ("MISSION_ACK",))) as q:
                ack = await self._exchange(
                    q,
                    lambda: self.link.send(
                        mav.mission_clear_all_encode(t.sysid, t.compid, t.mission_type), t.sysid
                    ),
                    _any,
                    op,
                    t,
                    "MISSION_CLEAR_ALL",
                    self.policy.timeout_s,
                )
        if ack.type != MavMissionResult.ACCEPTED:
            raise MissionAckError(op, sysid, ack.type, mission_type)

    async def set_current(self, sysid: int, seq: int, *, compid: int = 1) -> None:
        """Fly item ``seq`` now: ``MAV_CMD_DO_SET_MISSION_CURRENT`` (ArduPilot ≥ 4.1, PX4; recorded on
        ArduCopter: COMMAND_ACK ACCEPTED, then MISSION_CURRENT with that seq), confirmed by its ACK;
        firmware that does not know the command (UNSUPPORTED, or no answer to two tries) gets the
        MISSION_SET_CURRENT message, which ArduPilot marks "slated to be removed", confirmed by a
        MISSION_CURRENT with that seq. Any other refusal is a :class:`CommandError`."""
        t = _Target(sysid, compid, 0)
        mav = self.link.mav
        ack = await self._set_current_command(t, seq)
        if ack is not None and int(ack.result) == MavResult.ACCEPTED:
            return
        if ack is not None and int(ack.result) != MavResult.UNSUPPORTED:
            raise CommandError(sysid, "MAV_CMD_DO_SET_MISSION_CURRENT", int(ack.result), "")
        with self.link.expect(self._from(t, ("MISSION_CURRENT",))) as q:
            await self._exchange(
                q,
                lambda: self.link.send(mav.mission_set_current_encode(sysid, compid, seq), sysid),
                lambda m: m.seq == seq,
                "mission set current",
                t,
                "MISSION_SET_CURRENT",
                self.policy.timeout_s,
            )

    async def _set_current_command(self, t: _Target, seq: int) -> Message | None:
        """The COMMAND_ACK of DO_SET_MISSION_CURRENT (None: no answer to two tries)."""
        return await command_ack(self.link, t.sysid, t.compid, DO_SET_MISSION_CURRENT, [seq], self.policy, 2)

    # --- the whole job -------------------------------------------------------------------------------

    async def upload_verified(self, mission: Mission, current_seq: int = 0) -> list[MissionItem]:
        """Upload ``mission`` in its dialect, read it back and compare (ArduPilot's seq 0 is home: skipped).
        In flight, ``current_seq`` is the item being flown: PX4 continues from the item flagged current."""
        await self.upload(mission.sysid, mission.wire_items(current_seq=current_seq))
        return await self.verify(mission)

    async def verify(self, mission: Mission) -> list[MissionItem]:
        """The verify half of :meth:`upload_verified`: download and compare with what was uploaded."""
        got = await self.download(mission.sysid)
        check_download(mission, got)
        return got


class _ItemSender:
    """One upload's items, sent as the vehicle asks for them (the vehicle drives the transfer).

    Each request is answered at once, a repeated one too (our item was lost). After a quiet spell
    (:meth:`_quiet_s`) the item last sent goes again. ArduPilot answers an item it already holds with MISSION_ACK INVALID_SEQUENCE and keeps the
    transfer: the request for the next item was lost, so that item goes, unasked, once for each item so
    answered (ArduPilot refuses any item but the one it waits for, so a wrong guess changes nothing; the
    vehicle's own re-request sets us right). A vehicle silent for
    ``retries × timeout_s`` fails the upload.
    """

    def __init__(self, client: MissionClient, t: _Target, items: list[WireItem], q: asyncio.Queue[Message]):
        self.client, self.t, self.items, self.q = client, t, items, q
        self.highest = -1  # the highest seq the vehicle asked for
        self.sent: int | None = None  # the seq last sent
        self.sent_at = 0.0
        self.top = -1  # the highest seq sent
        self.guessed_after: int | None = None  # the item whose INVALID_SEQUENCE made us send the next one
        self.rtt_s: float | None = None

    def _send(self, seq: int) -> None:
        t, w = self.t, self.items[seq]
        link = self.client.link
        link.send(encode_item(link.mav, (t.sysid, t.compid), seq, w.current, w.item, t.mission_type), t.sysid)
        self.sent, self.sent_at = seq, asyncio.get_running_loop().time()
        self.top = max(self.top, seq)

    def _quiet_s(self) -> float:
        return _resend_after_s(self.client.policy, self.rtt_s)

    async def run(self, msg: Message) -> None:
        """Answer requests from ``msg`` (the answer to MISSION_COUNT) until the vehicle accepts the upload."""
        loop = asyncio.get_running_loop()
        policy = self.client.policy
        heard = loop.time()
        while True:
            if self._take(msg):
                return
            while True:
                left = heard + policy.retries * policy.timeout_s - loop.time()
                try:
                    msg = await asyncio.wait_for(self.q.get(), min(self._quiet_s(), max(left, 0.0)))
                    heard = loop.time()
                    break
                except TimeoutError:
                    if left <= self._quiet_s():
                        raise LinkTimeoutError(
                            "mission upload",
                            self.t.sysid,
                            f"MISSION_ITEM {self.sent}",
                            policy.retries,
                            policy.timeout_s,
                            self.client.link.signing_hint(),
                        ) from None
                    if self.sent is not None:
                        self._send(self.sent)

    def _take(self, msg: Message) -> bool:
        """Act on one message from the vehicle; True when the upload is finished."""
        op, t, n = "mission upload", self.t, len(self.items)
        if msg.get_type() != "MISSION_ACK":
            seq = int(msg.seq)
            if not 0 <= seq < n:
                raise LinkError(f"{op} to sysid {t.sysid}: vehicle requested seq {seq} of {n}")
            if self.sent is not None and seq == self.sent + 1:  # a round trip: item out, next request in
                rtt = asyncio.get_running_loop().time() - self.sent_at
                self.rtt_s = rtt if self.rtt_s is None else 0.8 * self.rtt_s + 0.2 * rtt
            self.highest = max(self.highest, seq)
            self.guessed_after = None
            self._send(seq)
            return False
        result = int(msg.type)
        if result == MavMissionResult.ACCEPTED:
            if self.top == n - 1:
                return True
            raise LinkError(f"{op} to sysid {t.sysid}: accepted after {self.top + 1} of {n} items")
        if result == MavMissionResult.INVALID_SEQUENCE and self.sent is not None:
            if self.guessed_after != self.sent and self.sent + 1 < n:  # it holds what we resent: its
                self.guessed_after = self.sent  # request for the next one was lost
                self._send(self.sent + 1)
            return False
        if result == MavMissionResult.ERROR and self.top == n - 1:
            # ArduPilot, no longer receiving, answers our repeat of the last item so: it had every item
            # and its ACCEPTED was lost. The verify that follows every upload decides.
            return True
        raise MissionAckError(op, t.sysid, result, t.mission_type)
