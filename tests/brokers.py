"""Test brokers: mosquitto on a free loopback port (persistence on, so a restart keeps sessions), amqtt embedded."""

from __future__ import annotations

import shutil
import socket
import subprocess
import time
from pathlib import Path

from aoa_rescue.bus.broker import BrokerAddress, free_tcp_port

MOSQUITTO = shutil.which("mosquitto") or (
    "/usr/sbin/mosquitto" if Path("/usr/sbin/mosquitto").exists() else None
)


def bridge_conf(to_port: int, name: str) -> str:
    """A mosquitto bridge to the broker on ``to_port`` carrying every operation topic both ways at QoS 1,
    its session kept (``cleansession false``) so messages queue while the link is down: what
    ``docs/field.md`` gives a team's laptop toward the command post."""
    return (
        f"\nconnection {name}\naddress 127.0.0.1:{to_port}\ntopic aoa/v2/# both 1\n"
        f"cleansession false\nclientid {name}\nrestart_timeout 1 2\nnotifications false\n"
    )


class Mosquitto:
    """A mosquitto process bound to 127.0.0.1 that can be stopped and restarted on the same port and store."""

    def __init__(self, workdir: Path, *, durable: bool = False, extra: str = "") -> None:
        self.port = free_tcp_port()
        self.dir = workdir
        workdir.mkdir(parents=True, exist_ok=True)
        self.conf = workdir / "mosquitto.conf"
        # durable: save after every change (autosave_on_changes), so a SIGKILL loses no acknowledged message
        self.conf.write_text(
            f"user root\nlistener {self.port} 127.0.0.1\nallow_anonymous true\npersistence true\n"
            f"persistence_location {workdir}/\nautosave_interval 1\nmax_queued_messages 100000\n"
            + ("autosave_on_changes true\n" if durable else "")
            + "log_dest none\n"
            + extra  # e.g. a bridge (``bridge_conf``)
        )
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def address(self) -> BrokerAddress:
        """Where clients connect."""
        return BrokerAddress("127.0.0.1", self.port)

    def start(self) -> None:
        """Start and wait until it accepts connections."""
        assert MOSQUITTO is not None
        self.proc = subprocess.Popen(
            [MOSQUITTO, "-c", str(self.conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("mosquitto did not start")

    def kill(self) -> None:
        """SIGKILL: no chance to save anything."""
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait(10)
            self.proc = None

    def stop(self) -> None:
        """SIGTERM: mosquitto saves its sessions and queues to its persistence file."""
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(10)
            self.proc = None
