"""An attacker on an open broker, as its own process: floods an operation's ToA topics with forged reports.

``python -m tests.flooder PORT OP TEMPLATE_JSON N``: N messages at QoS 1 (a tenth at QoS 0), built from a
genuine report (TEMPLATE_JSON): forged signatures under new pulse numbers (the attack that shrank σ),
unsigned copies, other operations, junk, and a few 1 MB payloads. Prints how many it sent.
"""

from __future__ import annotations

import json
import random
import sys
import time

import paho.mqtt.client as mqtt


def main() -> None:
    port, op, template, n = int(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3]), int(sys.argv[4])
    rng = random.Random(4)
    c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"flooder-{rng.getrandbits(32):08x}")
    c.max_inflight_messages_set(200)
    c.max_queued_messages_set(0)
    c.connect("127.0.0.1", port)
    c.loop_start()
    topic = f"aoa/v2/{op}/{template['team']}/{template['vehicle']}/toa"
    infos = []
    for i in range(n):
        body = dict(template)
        kind = i % 10
        body["pulse"] = 1_000_000 + i
        body["seq"] = 1_000_000 + i
        if kind < 6:
            body["sig"] = f"{rng.getrandbits(256):064x}"  # a forged signature
        elif kind == 6:
            body.pop("sig", None)
        elif kind == 7:
            body["op"] = "20250101-000000-000000"
        payload = json.dumps(body).encode()
        if kind == 8:
            payload = b"{" * rng.randint(1, 3000)
        if i % 5000 == 9:
            payload = b"x" * 1_000_000
        infos.append(c.publish(topic, payload, qos=0 if kind == 9 else 1))
    deadline = time.monotonic() + 120
    for info in infos:
        info.wait_for_publish(max(0.1, deadline - time.monotonic()))
    c.loop_stop()
    c.disconnect()
    print(sum(1 for i in infos if i.is_published()))


if __name__ == "__main__":
    main()
