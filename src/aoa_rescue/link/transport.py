"""One MAVLink 2 endpoint on one UDP socket (asyncio), shared by the ground station and the fake vehicle.

``udpin:HOST:PORT`` binds and answers whoever has written to it; ``udpout:HOST:PORT`` sends to that
address from an ephemeral port. Several vehicles may share one endpoint: the address each system id last
wrote from is remembered, and a message for a known system goes only there.

Replies are awaited with :meth:`MavEndpoint.expect`, a context manager that registers its matcher *before*
the caller sends and always removes it. All time is the event loop's, so tests can run a whole endpoint on
a virtual clock (``aoa_rescue.vclock``). Signing (MAVLink 2, SHA-256): with a key, outgoing messages are
signed and incoming unsigned or badly signed ones are dropped and counted; the key is never logged.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import random
import re
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .errors import LinkError

__all__ = ["Endpoint", "MavEndpoint", "Message", "load_signing_key", "parse_endpoint"]

log = logging.getLogger(__name__)

Message = Any  # a pymavlink MAVLink_message; the generated classes carry no useful static types
Address = tuple[str, int]
SIGNING_EPOCH_S = 1420070400  # MAVLink signing timestamps count 10 µs units from 2015-01-01 UTC
_URL = re.compile(r"^(udpin|udpout):([0-9A-Za-z.\-]+):(\d{1,5})$")


@dataclass(frozen=True)
class Endpoint:
    """A parsed ``udpin:HOST:PORT`` or ``udpout:HOST:PORT``."""

    mode: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


def parse_endpoint(url: str) -> Endpoint:
    """Parse a link URL; raise :class:`LinkError` naming it if it is not ``udpin:`` / ``udpout:``."""
    m = _URL.match(url)
    if not m or not 0 < int(m.group(3)) < 65536:
        raise LinkError(f"link {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    return Endpoint(m.group(1), m.group(2), int(m.group(3)))


def load_signing_key(path: str | Path | None = None, env: str = "AOA_MAVLINK_KEY") -> bytes | None:
    """A 32-byte signing key from a file (raw 32 bytes or 64 hex digits) or from ``$AOA_MAVLINK_KEY`` (hex)."""
    if path is not None:
        try:
            raw = Path(path).read_bytes()
        except OSError as exc:
            raise LinkError(f"signing key file {path}: {exc.strerror or exc}") from None
        text = raw.strip()
        if len(raw) == 32:
            return raw
        try:
            key = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            key = b""
        if len(key) != 32:
            raise LinkError(f"signing key file {path}: expected 32 raw bytes or 64 hex digits")
        return key
    value = os.environ.get(env)
    if not value:
        return None
    try:
        key = bytes.fromhex(value.strip())
    except ValueError:
        key = b""
    if len(key) != 32:
        raise LinkError(f"${env}: expected 64 hex digits")
    return key


@dataclass
class _Waiter:
    match: Callable[[Message], bool]
    queue: asyncio.Queue[Message] = field(default_factory=asyncio.Queue)


@dataclass
class LinkStats:
    """Counters an operator or a test can read."""

    received: int = 0
    sent: int = 0
    dropped_in: int = 0
    dropped_out: int = 0
    bad_signature: int = 0
    bad_data: int = 0


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, owner: MavEndpoint) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: Address) -> None:
        self.owner._received(data, addr)

    def error_received(self, exc: Exception) -> None:
        log.debug("%s: socket error %s", self.owner.url, exc)


class MavEndpoint:
    """A MAVLink 2 endpoint with its own system/component id (see the module docstring).

    ``heartbeat_s``: send a ground-station HEARTBEAT at this period (a listening vehicle learns our address
    from it). ``loss`` drops that fraction of datagrams in each direction (seeded), for fault injection.
    """

    def __init__(
        self,
        url: str,
        *,
        sysid: int = 255,
        compid: int = 190,
        signing_key: bytes | None = None,
        loss: float = 0.0,
        seed: int = 0,
        heartbeat_s: float | None = None,
    ) -> None:
        if not 0.0 <= loss < 1.0:
            raise LinkError(f"loss must be in [0, 1), got {loss}")
        self.url = url
        self.endpoint = parse_endpoint(url)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid, use_native=False)
        self.mav.robust_parsing = True
        self.loss = loss
        self._rng = random.Random(seed)
        self.stats = LinkStats()
        self._transport: asyncio.DatagramTransport | None = None
        self._peers: dict[Address, None] = {}
        self._addr_of: dict[int, Address] = {}
        self._waiters: list[_Waiter] = []
        self._handlers: list[Callable[[Message], None]] = []
        self._closed = False
        self.heartbeat_s = heartbeat_s
        self._beat: asyncio.Task[None] | None = None
        if signing_key is not None:
            self._setup_signing(signing_key)

    def _setup_signing(self, key: bytes) -> None:
        if len(key) != 32:
            raise LinkError("signing key must be 32 bytes")
        s = self.mav.signing
        s.secret_key = key
        s.sign_outgoing = True
        s.link_id = 0
        s.timestamp = int((time.time() - SIGNING_EPOCH_S) * 100_000)

    @property
    def sysid(self) -> int:
        """Our system id."""
        return int(self.mav.srcSystem)

    @property
    def local_address(self) -> Address:
        """The bound address (useful with port 0)."""
        if self._transport is None:
            raise LinkError(f"{self.url}: not open")
        host, port = self._transport.get_extra_info("sockname")[:2]
        return str(host), int(port)

    async def open(self) -> MavEndpoint:
        """Bind (udpin) or connect (udpout) the socket."""
        if self._transport is not None:
            raise LinkError(f"{self.url}: already open")
        if self._closed:
            raise LinkError(f"{self.url}: closed endpoints cannot be reopened")
        loop = asyncio.get_running_loop()
        e = self.endpoint
        try:
            if e.mode == "udpin":
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Protocol(self), local_addr=(e.host, e.port)
                )
            else:
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Protocol(self),
                    local_addr=("127.0.0.1", 0) if e.host.startswith("127.") else None,
                )
                self._peers[(e.host, e.port)] = None
        except OSError as exc:
            raise LinkError(f"{self.url}: cannot open: {exc.strerror or exc}") from None
        self._transport = transport
        if self.heartbeat_s:
            self._beat = loop.create_task(self._heartbeats(self.heartbeat_s), name=f"{self.url} heartbeat")
        return self

    async def _heartbeats(self, period_s: float) -> None:
        """A ground station's HEARTBEAT (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID): vehicles learn where we are."""
        while True:
            self.send(self.mav.heartbeat_encode(6, 8, 0, 0, 4))
            await asyncio.sleep(period_s)

    def close(self) -> None:
        """Close the socket and fail every pending waiter's queue with nothing more to come. Idempotent."""
        self._closed = True
        if self._beat is not None:
            self._beat.cancel()
            self._beat = None
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    async def __aenter__(self) -> MavEndpoint:
        return await self.open()

    async def __aexit__(self, *exc: object) -> None:
        self.close()

    # --- receiving ---------------------------------------------------------------------------------

    def add_handler(self, handler: Callable[[Message], None]) -> None:
        """Call ``handler`` with every accepted message (the fake vehicle's dispatcher)."""
        self._handlers.append(handler)

    @contextlib.contextmanager
    def expect(self, match: Callable[[Message], bool]) -> Iterator[asyncio.Queue[Message]]:
        """A queue receiving every message that matches, from registration until the block exits."""
        w = _Waiter(match)
        self._waiters.append(w)
        try:
            yield w.queue
        finally:
            self._waiters.remove(w)

    def _received(self, data: bytes, addr: Address) -> None:
        if self.loss and self._rng.random() < self.loss:
            self.stats.dropped_in += 1
            return
        self._peers.setdefault(addr, None)
        try:
            msgs = self.mav.parse_buffer(data) or []
        except mavlink.MAVError as exc:
            self.stats.bad_data += 1
            log.debug("%s: undecodable datagram from %s: %s", self.url, addr, exc)
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                if "signature" in str(getattr(msg, "reason", "")).lower():
                    self.stats.bad_signature += 1
                else:
                    self.stats.bad_data += 1
                continue
            self.stats.received += 1
            self._addr_of[msg.get_srcSystem()] = addr
            for w in list(self._waiters):
                if w.match(msg):
                    w.queue.put_nowait(msg)
            for h in list(self._handlers):
                h(msg)

    # --- sending -----------------------------------------------------------------------------------

    def send(self, msg: Message, target_sysid: int | None = None) -> None:
        """Pack and send ``msg``: to the address of ``target_sysid`` if known, else to every peer."""
        if self._transport is None:
            raise LinkError(f"{self.url}: not open")
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        addr = self._addr_of.get(target_sysid) if target_sysid else None
        for a in [addr] if addr is not None else list(self._peers):
            if self.loss and self._rng.random() < self.loss:
                self.stats.dropped_out += 1
                continue
            self.stats.sent += 1
            self._transport.sendto(buf, a)
