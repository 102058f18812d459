"""Brokers: the embedded default (amqtt, in-process, 127.0.0.1 on a free port) and an address type.

amqtt speaks MQTT 3.1.1 only and queues nothing for anonymous clients that are offline, so it is the
zero-setup default for a laptop demo; real deployments name a mosquitto broker (``mqtt://HOST:PORT``,
``mqtts://`` for TLS; user name in ``bus.username``, password in ``$AOA_MQTT_PASSWORD``).
"""

from __future__ import annotations

import logging
import os
import socket
import ssl
from dataclasses import dataclass
from types import TracebackType
from urllib.parse import urlparse

import aiomqtt
from amqtt.broker import Broker

from aoa_rescue.errors import AoaRescueError

__all__ = ["BrokerAddress", "BusError", "EmbeddedBroker", "free_tcp_port"]


class BusError(AoaRescueError):
    """A bus problem a user should see in one line (broker unreachable, bad address)."""


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass(frozen=True)
class BrokerAddress:
    """Where the broker is and how to log in."""

    host: str
    port: int = 1883
    tls: bool = False
    username: str | None = None
    password: str | None = None
    ca_file: str | None = None

    @classmethod
    def parse(cls, url: str, username: str | None = None, ca_file: str | None = None) -> BrokerAddress:
        """``mqtt://HOST[:PORT]`` or ``mqtts://HOST[:PORT]``; the password comes from ``$AOA_MQTT_PASSWORD``."""
        u = urlparse(url)
        if u.scheme not in ("mqtt", "mqtts") or not u.hostname:
            raise BusError(f"broker {url!r}: expected mqtt://HOST[:PORT] or mqtts://HOST[:PORT]")
        tls = u.scheme == "mqtts"
        try:
            port = u.port
        except ValueError:  # out of range, or not a number
            port = -1
        if port is not None and not 0 < port < 65536:
            raise BusError(f"broker {url!r}: the port must be 1–65535")
        return cls(
            u.hostname,
            port or (8883 if tls else 1883),
            tls,
            username or u.username,
            os.environ.get("AOA_MQTT_PASSWORD") or u.password,
            ca_file,
        )

    @property
    def url(self) -> str:
        """The URL (without credentials)."""
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"

    def client(
        self, identifier: str, *, clean_session: bool, will: aiomqtt.Will | None = None, timeout: float = 10.0
    ) -> aiomqtt.Client:
        """An aiomqtt client for this broker (MQTT 3.1.1, which amqtt and mosquitto both speak)."""
        tls = aiomqtt.TLSParameters(ca_certs=self.ca_file, cert_reqs=ssl.CERT_REQUIRED) if self.tls else None
        client = aiomqtt.Client(
            self.host,
            self.port,
            identifier=identifier,
            clean_session=clean_session,
            will=will,
            username=self.username,
            password=self.password,
            tls_params=tls,
            timeout=timeout,
            keepalive=10,
        )
        # our reporters keep a window of reports in flight on purpose; aiomqtt warns above 10 by default
        client.pending_calls_threshold = 64
        return client


class EmbeddedBroker:
    """amqtt on 127.0.0.1, started and stopped with ``async with``."""

    def __init__(self, port: int | None = None) -> None:
        self.port = port or free_tcp_port()
        self._broker: Broker | None = None

    @property
    def address(self) -> BrokerAddress:
        """Where clients connect."""
        return BrokerAddress("127.0.0.1", self.port)

    async def __aenter__(self) -> EmbeddedBroker:
        for name in ("amqtt", "transitions"):  # amqtt logs its own cancellation at shutdown as an error
            logging.getLogger(name).setLevel(logging.CRITICAL)
        config = {
            "listeners": {"default": {"type": "tcp", "bind": f"127.0.0.1:{self.port}"}},
            "plugins": {"amqtt.plugins.authentication.AnonymousAuthPlugin": {"allow_anonymous": True}},
        }
        self._broker = Broker(config)
        await self._broker.start()
        return self

    async def __aexit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._broker is not None:
            await self._broker.shutdown()
            self._broker = None
