"""Link addresses as the scenario and the command line write them, parsed in one place: a leaf that the
scenario (validation) and the link (``link.transport``) both use."""

from __future__ import annotations

import re
from dataclasses import dataclass

from aoa_rescue.errors import EndpointError

__all__ = ["BAUDS", "LINK_FORMS", "Endpoint", "parse_endpoint"]

_URL = re.compile(r"^(udpin|udpout|tcp|tcpin):([0-9A-Za-z.\-]+):(\d{1,5})$")
_SERIAL = re.compile(r"^(?:serial:)?(/dev/[^\s:]+|COM\d+):(\d{3,7})$")
BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000, 1500000, 2000000)
LINK_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or DEVICE:BAUD"


@dataclass(frozen=True)
class Endpoint:
    """A parsed link: ``mode`` is udpin, udpout, tcp, tcpin or serial (``host`` the device, ``port`` the
    baud rate)."""

    mode: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"

    @property
    def stream(self) -> bool:
        """A byte stream (TCP, serial) rather than datagrams."""
        return self.mode in ("tcp", "tcpin", "serial")


def parse_endpoint(url: str) -> Endpoint:
    """Parse a link (module docstring); raise :class:`EndpointError` naming it if it is none of those."""
    serial = _SERIAL.match(url)
    if serial:
        baud = int(serial.group(2))
        if baud not in BAUDS:
            raise EndpointError(f"link {url!r}: baud rate {baud} is not one of {', '.join(map(str, BAUDS))}")
        return Endpoint("serial", serial.group(1), baud)
    m = _URL.match(url)
    if not m or not 0 < int(m.group(3)) < 65536:
        raise EndpointError(f"link {url!r}: expected {LINK_FORMS}")
    return Endpoint(m.group(1), m.group(2), int(m.group(3)))
