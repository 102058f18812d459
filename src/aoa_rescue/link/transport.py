"""One MAVLink 2 endpoint on one link (asyncio), shared by the ground station and the fake vehicle.

Links, as MAVProxy and QGroundControl name them:

- ``udpin:HOST:PORT`` binds and answers whoever has written to it; ``udpout:HOST:PORT`` sends to that
  address from an ephemeral port. The address each system id last wrote from is remembered, and a
  message for a known system goes only there.
- ``tcp:HOST:PORT`` connects to a TCP server (ArduPilot SITL's serial ports, a telemetry bridge) and
  connects again, with a bounded back-off, whenever the connection drops; ``tcpin:HOST:PORT`` is such
  a server (one client at a time, as SITL's ports are; a new client replaces the old).
- ``serial:DEVICE:BAUD`` or just ``DEVICE:BAUD`` (``/dev/ttyUSB0:57600``, ``/dev/ttyAMA0:921600``): a
  serial port, e.g. a telemetry radio that may carry several vehicles (system ids) at once.

Several vehicles may share one endpoint whatever the link.

Replies are awaited with :meth:`MavEndpoint.expect`, a context manager that registers its matcher *before*
the caller sends and always removes it. All time is the event loop's, so tests can run a whole endpoint on
a virtual clock (``aoa_rescue.vclock``). Signing (MAVLink 2, SHA-256): with a key, outgoing messages are
signed and incoming unsigned or badly signed ones are dropped and counted; the key is never logged.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import random
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from aoa_rescue.aio import supervised
from aoa_rescue.endpoints import Endpoint, parse_endpoint
from aoa_rescue.errors import EndpointError
from aoa_rescue.link.carriers import StreamCarrier
from aoa_rescue.link.errors import LinkError

__all__ = ["Endpoint", "MavEndpoint", "Message", "load_signing_key", "parse_endpoint"]

log = logging.getLogger(__name__)

MAX_PEERS = 64  # addresses a datagram link answers: every sender of valid MAVLink, up to this many
REBIND_AFTER_S = 3.0  # a system id moves to a new address only once its old one has been silent this long
# a datagram socket's receive buffer, asked for (the kernel caps it at net.core.rmem_max): Linux's default
# 208 KiB holds about 170 small datagrams, and a loop busy for a moment (a starved machine, a burst of
# telemetry from several vehicles on one port) overflowed it: measured 1,500-2,300 datagrams dropped in
# a 60x simulation on a third of a core, position samples among them (a hover's edge pulses then lost)
RCVBUF_BYTES = 4 * 1024 * 1024

Message = Any  # a pymavlink MAVLink_message; the generated classes carry no useful static types
Address = tuple[str, int]
SIGNING_EPOCH_S = 1420070400  # MAVLink signing timestamps count 10 µs units from 2015-01-01 UTC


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


def _signed_frame(msg: Message) -> bool:
    """A MAVLink 2 frame that carries a signature (pymavlink marks one signed only when it checked it)."""
    buf = msg.get_msgbuf()
    return len(buf) > 2 and buf[0] == 0xFD and bool(buf[2] & 0x01)


@dataclass
class LinkStats:
    """Counters an operator or a test can read."""

    received: int = 0
    sent: int = 0
    dropped_in: int = 0
    dropped_out: int = 0
    bad_signature: int = 0
    signed_unchecked: int = 0  # signed frames on a link without a key: the vehicle expects signed commands
    bad_data: int = 0
    handler_errors: int = 0  # a message handler raised: counted and logged, the other handlers still run
    rebinds_refused: int = 0  # a system id heard from another address while its own is alive (a spoofer)
    peers_refused: int = 0  # senders beyond ``MAX_PEERS``: never answered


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
        try:
            self.endpoint = parse_endpoint(url)
        except EndpointError as exc:
            raise LinkError(str(exc)) from None
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid, use_native=False)
        self.mav.robust_parsing = True
        self.loss = loss
        self._rng = random.Random(seed)
        self.stats = LinkStats()
        self._transport: asyncio.DatagramTransport | None = None
        # tcp, tcpin, serial: the bytes' carrier (``carriers``)
        self._carrier = StreamCarrier(url, self.endpoint, self._received) if self.endpoint.stream else None
        self._opened = False
        self._peers: dict[Address, None] = {}
        self._heard_at: dict[Address, float] = {}  # when each peer last sent a valid message (monotonic)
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
        if self._carrier is not None and self._carrier.server_address is not None:
            return self._carrier.server_address
        if self._transport is None:
            raise LinkError(f"{self.url}: not open")
        host, port = self._transport.get_extra_info("sockname")[:2]
        return str(host), int(port)

    @property
    def connected(self) -> bool:
        """A stream link has a live connection (datagram links are always "connected" once open)."""
        return self._transport is not None or (self._carrier is not None and self._carrier.connected)

    async def open(self) -> MavEndpoint:
        """Bind (udpin, tcpin), connect (udpout, tcp) or open the serial port."""
        if self._opened:
            raise LinkError(f"{self.url}: already open")
        if self._closed:
            raise LinkError(f"{self.url}: closed endpoints cannot be reopened")
        loop = asyncio.get_running_loop()
        if self._carrier is not None:
            try:
                await self._carrier.open()
            except OSError as exc:
                raise LinkError(f"{self.url}: cannot open: {exc.strerror or exc}") from None
        else:
            await self._open_udp()
        self._opened = True
        if self.heartbeat_s:
            self._beat = loop.create_task(self._heartbeats(self.heartbeat_s), name=f"{self.url} heartbeat")
            supervised(self._beat)
        return self

    async def _open_udp(self) -> None:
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
        sock = transport.get_extra_info("socket")
        with contextlib.suppress(OSError, AttributeError):  # a smaller buffer still works
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        self._transport = transport

    async def _heartbeats(self, period_s: float) -> None:
        """A ground station's HEARTBEAT (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID): vehicles learn where we are."""
        while True:
            self.send(self.mav.heartbeat_encode(6, 8, 0, 0, 4))
            await asyncio.sleep(period_s)

    def close(self) -> None:
        """Close the socket, connection or port. Idempotent."""
        self._closed = True
        if self._beat is not None:
            self._beat.cancel()
            self._beat = None
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._carrier is not None:
            self._carrier.close()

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

    def signing_hint(self) -> str:
        """Why a vehicle that sends frames may not answer (for a timeout's message): they fail our key's
        check (it has another), or they are signed and we sign nothing (it ignores unsigned commands)."""
        st = self.stats
        if st.bad_signature:
            return (
                f"{st.bad_signature} frames on this link failed the signature check: the vehicle signs with "
                "another MAVLink key (install ours with SETUP_SIGNING, or use its key)"
            )
        if st.signed_unchecked:
            return (
                f"the vehicle signs its frames ({st.signed_unchecked} so far) and this link signs nothing: "
                "give the ground station its MAVLink key (--signing-key or $AOA_MAVLINK_KEY)"
            )
        if st.received == 0:
            return "nothing at all came back on this link: a wrong address or port" + (
                ", or a vehicle that takes only signed frames (--signing-key)"
                if self.mav.signing.secret_key is None
                else ""
            )
        return ""

    def _received(self, data: bytes, addr: Address) -> None:
        if self.loss and self._rng.random() < self.loss:
            self.stats.dropped_in += 1
            return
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
            if self.mav.signing.secret_key is None and _signed_frame(msg):
                self.stats.signed_unchecked += 1
            self._learn(addr, msg.get_srcSystem())
            for w in list(self._waiters):
                if w.match(msg):
                    w.queue.put_nowait(msg)
            for h in list(self._handlers):
                try:
                    h(msg)
                except Exception:  # one handler's bug must not drop the others' messages, nor the link
                    self.stats.handler_errors += 1
                    if self.stats.handler_errors <= 3 or self.stats.handler_errors % 1000 == 0:
                        log.exception(
                            "%s: a handler failed on %s (%d so far)",
                            self.url,
                            msg.get_type(),
                            self.stats.handler_errors,
                        )

    def _learn(self, addr: Address, sysid: int) -> None:
        """A valid message (signed, when signing is on) from ``addr``: it becomes a peer (up to ``MAX_PEERS``)
        and, unless its system id is alive at another address, that id's return address (a spoofed
        HEARTBEAT cannot take a live vehicle's commands and mission items)."""
        now = time.monotonic()
        if addr not in self._peers:
            if len(self._peers) >= MAX_PEERS:
                self.stats.peers_refused += 1
                return
            self._peers[addr] = None
        self._heard_at[addr] = now
        bound = self._addr_of.get(sysid)
        if bound is None or bound == addr or now - self._heard_at.get(bound, -math.inf) > REBIND_AFTER_S:
            self._addr_of[sysid] = addr
        else:
            self.stats.rebinds_refused += 1

    # --- sending -----------------------------------------------------------------------------------

    def send(self, msg: Message, target_sysid: int | None = None) -> None:
        """Pack and send ``msg``: to the address of ``target_sysid`` if known, else to every peer (a stream
        link has one peer; with no connection at the moment the message is counted as dropped)."""
        if not self._opened or self._closed:
            raise LinkError(f"{self.url}: not open")
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        if self._carrier is not None:
            self._send_stream(buf)
            return
        assert self._transport is not None
        addr = self._addr_of.get(target_sysid) if target_sysid else None
        for a in [addr] if addr is not None else list(self._peers):
            if self.loss and self._rng.random() < self.loss:
                self.stats.dropped_out += 1
                continue
            self.stats.sent += 1
            self._transport.sendto(buf, a)

    def forward(self, msg: Message) -> None:
        """Send a received message on, unchanged (its own sender's ids and signature), to every peer but the
        one it came from: routing, as an autopilot routes a companion computer's messages."""
        if not self._opened or self._closed:
            return
        buf = msg.get_msgbuf()
        came_from = self._addr_of.get(msg.get_srcSystem())
        if self._carrier is not None:
            return  # one peer: the sender itself
        assert self._transport is not None
        for a in list(self._peers):
            if a != came_from:
                self.stats.sent += 1
                self._transport.sendto(buf, a)

    def _send_stream(self, buf: bytes) -> None:
        assert self._carrier is not None
        if (self.loss and self._rng.random() < self.loss) or not self._carrier.write(buf):
            self.stats.dropped_out += 1
            return
        self.stats.sent += 1
