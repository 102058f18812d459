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


RABBITMQ_SERVER = (
    "/usr/lib/rabbitmq/bin/rabbitmq-server"
    if Path("/usr/lib/rabbitmq/bin/rabbitmq-server").exists()
    else None
)
RABBITMQ_START_S = 60.0  # an Erlang node boots in about 10 s idle; a loaded CI machine takes longer


class RabbitMQ:
    """A RabbitMQ node (Debian's ``rabbitmq-server``, its MQTT plugin on) whose every listener, Erlang's
    port mapper and distribution included, is on 127.0.0.1; stopped and restarted on the same ports and
    database, so durable sessions and retained messages survive a restart as they do in the field."""

    def __init__(self, workdir: Path) -> None:
        self.dir = workdir
        workdir.mkdir(parents=True, exist_ok=True)
        self.port, amqp, epmd, dist = (free_tcp_port() for _ in range(4))
        self.epmd_port = epmd
        (workdir / "rabbitmq.conf").write_text(
            f"listeners.tcp.1 = 127.0.0.1:{amqp}\nmqtt.listeners.tcp.1 = 127.0.0.1:{self.port}\n"
            "mqtt.allow_anonymous = true\nloopback_users = none\n"
            "log.file = false\nlog.console = true\nlog.console.level = warning\n"
        )
        (workdir / "enabled_plugins").write_text("[rabbitmq_mqtt].\n")
        self.env = {
            "PATH": "/usr/bin:/bin:/usr/sbin:/sbin",
            "HOME": str(workdir),  # the Erlang cookie lives here
            "RABBITMQ_NODENAME": f"aoatest{self.port}@localhost",
            "RABBITMQ_CONFIG_FILE": str(workdir / "rabbitmq.conf"),
            "RABBITMQ_MNESIA_BASE": str(workdir / "mnesia"),
            "RABBITMQ_LOG_BASE": str(workdir / "log"),
            "RABBITMQ_ENABLED_PLUGINS_FILE": str(workdir / "enabled_plugins"),
            "ERL_EPMD_ADDRESS": "127.0.0.1",
            "ERL_EPMD_PORT": str(epmd),
            "RABBITMQ_DIST_PORT": str(dist),
            "RABBITMQ_SERVER_ADDITIONAL_ERL_ARGS": "-kernel inet_dist_use_interface {127,0,0,1}",
        }
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def address(self) -> BrokerAddress:
        """Where MQTT clients connect."""
        return BrokerAddress("127.0.0.1", self.port)

    def start(self) -> None:
        """Boot the node and wait (bounded) until its MQTT listener accepts connections."""
        assert RABBITMQ_SERVER is not None
        log = (self.dir / "server.log").open("ab")
        self.proc = subprocess.Popen([RABBITMQ_SERVER], env=self.env, stdout=log, stderr=log, cwd=self.dir)
        deadline = time.monotonic() + RABBITMQ_START_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"rabbitmq-server exited: see {self.dir / 'server.log'}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.2)
        raise RuntimeError(f"rabbitmq-server did not start in {RABBITMQ_START_S:.0f} s")

    def stop(self) -> None:
        """SIGTERM: the node shuts down cleanly, its durable queues and retained messages on disk."""
        if self.proc is not None:
            self.proc.terminate()
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
            self.proc = None

    def close(self) -> None:
        """Stop the node and the port mapper it started."""
        self.stop()
        subprocess.run(
            ["epmd", "-port", str(self.epmd_port), "-kill"],
            env=self.env,
            capture_output=True,
            timeout=10,
            check=False,
        )
