"""The byte carriers of the stream links a MAVLink endpoint may run on: ``tcp`` (a client that connects
again, with a bounded back-off, whenever the connection drops), ``tcpin`` (a server, one client at a time,
as ArduPilot SITL's serial ports are: a new client replaces the old) and ``serial`` (a port, e.g. a
telemetry radio). Bytes in go to the endpoint's parser; a write without a connection says so (False),
and the endpoint counts it dropped. No MAVLink here: the endpoint frames, signs and routes."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from typing import Any

from aoa_rescue.aio import supervised
from aoa_rescue.endpoints import Endpoint

__all__ = ["TCP_BACKOFF_S", "StreamCarrier"]

log = logging.getLogger(__name__)

TCP_BACKOFF_S = (0.5, 1.0, 2.0, 5.0)  # reconnect delays, the last repeated while the carrier is open
TCP_CONNECT_S = 5.0  # one connection attempt at most this long

Address = tuple[str, int]


class _StreamProtocol(asyncio.Protocol):
    """One TCP connection: bytes in to the carrier; the carrier writes to the newest connection."""

    def __init__(self, owner: StreamCarrier) -> None:
        self.owner = owner
        self.lost = asyncio.get_running_loop().create_future()
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.owner._connected(self)

    def data_received(self, data: bytes) -> None:
        self.owner.received(data, ("stream", 0))

    def connection_lost(self, exc: Exception | None) -> None:
        log.info("%s: connection closed%s", self.owner.url, f" ({exc})" if exc else "")
        if not self.lost.done():
            self.lost.set_result(None)
        self.owner._disconnected(self)


class StreamCarrier:
    """The bytes of one stream link (module docstring); ``received(data, address)`` gets what arrives."""

    def __init__(self, url: str, endpoint: Endpoint, received: Callable[[bytes, Address], None]) -> None:
        self.url, self.endpoint, self.received = url, endpoint, received
        self._stream: _StreamProtocol | None = None  # tcp / tcpin: the connection we write to
        self._server: asyncio.Server | None = None
        self._serial: Any = None  # serial.Serial for serial links
        self._keeper: asyncio.Task[None] | None = None
        self._closed = False

    @property
    def connected(self) -> bool:
        """A live connection (or an open port)."""
        return self._stream is not None or self._serial is not None

    @property
    def server_address(self) -> Address | None:
        """The address a ``tcpin`` server is bound to (None for the others)."""
        if self._server is None:
            return None
        host, port = self._server.sockets[0].getsockname()[:2]
        return str(host), int(port)

    async def open(self) -> None:
        """Listen (tcpin), connect and keep connected (tcp) or open the port (serial); OSError if not."""
        loop = asyncio.get_running_loop()
        e = self.endpoint
        if e.mode == "tcpin":
            self._server = await loop.create_server(lambda: _StreamProtocol(self), e.host, e.port)
        elif e.mode == "tcp":
            proto = await self._connect_tcp()
            self._keeper = loop.create_task(self._keep_connected(proto), name=f"{self.url} reconnect")
            supervised(self._keeper)
        else:
            self._open_serial()

    async def _connect_tcp(self) -> _StreamProtocol:
        loop = asyncio.get_running_loop()
        e = self.endpoint
        _, proto = await asyncio.wait_for(
            loop.create_connection(lambda: _StreamProtocol(self), e.host, e.port), TCP_CONNECT_S
        )
        return proto

    async def _keep_connected(self, proto: _StreamProtocol) -> None:
        """tcp: when the connection drops (the vehicle rebooted, the bridge restarted), connect again."""
        attempt = 0
        while not self._closed:
            await proto.lost
            while not self._closed:
                await asyncio.sleep(TCP_BACKOFF_S[min(attempt, len(TCP_BACKOFF_S) - 1)])
                attempt += 1
                try:
                    proto = await self._connect_tcp()
                except (OSError, TimeoutError) as exc:
                    log.info("%s: reconnect failed: %s", self.url, exc)
                    continue
                log.info("%s: reconnected", self.url)
                attempt = 0
                break

    def _open_serial(self) -> None:
        import serial  # pyserial

        e = self.endpoint
        try:
            port = serial.Serial(e.host, e.port, timeout=0, write_timeout=0, exclusive=True)
        except (serial.SerialException, ValueError) as exc:
            raise OSError(str(exc)) from None
        self._serial = port
        asyncio.get_running_loop().add_reader(port.fileno(), self._serial_readable)

    def _serial_readable(self) -> None:
        try:
            data = self._serial.read(self._serial.in_waiting or 1)
        except Exception as exc:  # a USB radio unplugged: say so once, keep the endpoint for the operator
            log.warning("%s: serial read failed: %s", self.url, exc)
            asyncio.get_running_loop().remove_reader(self._serial.fileno())
            return
        if data:
            self.received(data, ("serial", 0))

    def _connected(self, proto: _StreamProtocol) -> None:
        if self._stream is not None and self._stream is not proto and self._stream.transport is not None:
            self._stream.transport.close()  # tcpin: a new client replaces the old, as on SITL
        self._stream = proto

    def _disconnected(self, proto: _StreamProtocol) -> None:
        if self._stream is proto:
            self._stream = None

    def write(self, buf: bytes) -> bool:
        """Write one frame; False when it could not go (no connection, a full radio buffer, a vanished
        device)."""
        if self._serial is not None:
            try:
                self._serial.write(buf)
            except Exception as exc:  # write_timeout 0: a full buffer raises rather than blocks
                log.debug("%s: serial write failed: %s", self.url, exc)
                return False
            return True
        if self._stream is not None and self._stream.transport is not None:
            self._stream.transport.write(buf)
            return True
        return False

    def close(self) -> None:
        """Close the connection, server or port. Idempotent."""
        self._closed = True
        if self._keeper is not None:
            self._keeper.cancel()
            self._keeper = None
        if self._stream is not None and self._stream.transport is not None:
            self._stream.transport.close()
        self._stream = None
        if self._server is not None:
            self._server.close()
            self._server = None
        if self._serial is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._serial.fileno())
            self._serial.close()
            self._serial = None
