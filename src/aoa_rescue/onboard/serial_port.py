"""The UWB receiver's serial port (``DEVICE:BAUD``): opened, read line by line into its line protocol's
parser (:class:`~aoa_rescue.onboard.receivers.SerialReceiver`), opened again when it fails. The I/O of the
receiver only: what a line means is the parser's."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from aoa_rescue.onboard.receivers import Arrival, SerialReceiver

__all__ = ["read_serial"]

REOPEN_S = 2.0  # a port that cannot be opened is tried again this often
MAX_PARTIAL_LINE = 4096  # bytes of an unfinished line kept (a receiver that never sends a newline)


async def read_serial(
    spec: str, base_s: float, hear: Callable[[Arrival], None], health: Callable[[str], None]
) -> None:
    """Read the receiver on ``spec`` until cancelled: each arrival to ``hear``; the port's state to
    ``health`` ("ok", or what failed: it cannot be opened, a read failed, no PPS), said on every change."""
    import serial  # pyserial

    device, _, baud = spec.rpartition(":")
    parser = SerialReceiver(base_s)
    loop = asyncio.get_running_loop()
    while True:
        try:
            port = serial.Serial(device, int(baud), timeout=0)
        except (serial.SerialException, ValueError) as exc:
            health(f"cannot open {device}: {exc}"[:60])
            await asyncio.sleep(REOPEN_S)
            continue
        health("ok")
        buf = b""
        ready = asyncio.Event()
        loop.add_reader(port.fileno(), ready.set)
        try:
            while True:
                await ready.wait()
                ready.clear()
                try:
                    buf += port.read(port.in_waiting or 1)
                except serial.SerialException as exc:
                    health(f"read failed: {exc}"[:60])
                    break
                *lines, buf = buf.split(b"\n")
                buf = buf[-MAX_PARTIAL_LINE:]
                for line in lines:
                    stale = parser.stale
                    a = parser.feed(line.decode("ascii", "replace"))
                    if parser.stale > stale:
                        health("no PPS: not measuring")  # said once, counted
                    if a is not None:
                        health("ok")
                        hear(a)
        finally:
            loop.remove_reader(port.fileno())
            port.close()
        await asyncio.sleep(1.0)
