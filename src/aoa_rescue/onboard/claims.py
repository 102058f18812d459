"""How an agent finds its operation: the retained claims of the ground stations on the bus, the newest
genuine one (signed with its team's key) winning; it waits for the broker and for a claim. And how it
knows that operation has ended: its genuine claim says ``finished``."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import secrets

import aiomqtt

from aoa_rescue.aio import Backoff
from aoa_rescue.bus.broker import BrokerAddress
from aoa_rescue.report import MAX_PAYLOAD_BYTES, PREFIX, control_signed, ground_status_topic

__all__ = ["find_operation", "until_finished"]

log = logging.getLogger(__name__)

CLAIMS_GATHER_S = 0.5  # after the first valid claim, how long the other retained ones may take to arrive


async def find_operation(
    broker: BrokerAddress,
    op: str | None,
    timeout_s: float | None = None,
    *,
    team: str | None = None,
    key: bytes | None = None,
) -> tuple[str, float]:
    """The operation to report to and its base time: ``op`` if given (its claim must carry ``started_s``),
    else the newest live one the ground station claims. With a team ``key`` only a claim that key signed
    counts (``report.control_signed``): an unsigned or forged one is logged and ignored. Waits for a
    claim, and for the broker itself (an agent boots before the ground station, or the broker): bounded
    by ``timeout_s`` when given."""
    loop = asyncio.get_running_loop()
    deadline = None if timeout_s is None else loop.time() + timeout_s
    while True:
        try:
            async with asyncio.timeout(None if deadline is None else max(deadline - loop.time(), 0.01)):
                return await _claimed(broker, op, team, key)
        except aiomqtt.MqttError as exc:
            log.info("broker %s: %s; trying again", broker.url, exc)
        except TimeoutError:
            break
        if deadline is not None and loop.time() > deadline:
            break
        await asyncio.sleep(1.0)
    raise TimeoutError(f"no ground station claims an operation on {broker.url}")


async def _claimed(
    broker: BrokerAddress, op: str | None, team: str | None, key: bytes | None
) -> tuple[str, float]:
    topic = f"{PREFIX}/{op or '+'}/ground/status"
    found: dict[str, float] = {}
    async with broker.client(
        f"aoa-agent-probe-{os.getpid()}-{secrets.token_hex(3)}", clean_session=True
    ) as c:
        await c.subscribe(topic, qos=1)
        messages = aiter(c.messages)
        while True:
            try:
                async with asyncio.timeout(CLAIMS_GATHER_S if found else None):
                    m = await anext(messages)
            except (TimeoutError, StopAsyncIteration):
                break
            with contextlib.suppress(ValueError, TypeError, RecursionError, AttributeError):
                payload = m.payload if isinstance(m.payload, (bytes, bytearray)) else str(m.payload).encode()
                body = json.loads(bytes(payload)[:MAX_PAYLOAD_BYTES])
                if body.get("state") != "online" or not isinstance(body.get("started_s"), (int, float)):
                    continue
                if key is not None and not control_signed(key, str(m.topic), body, team):
                    log.warning(
                        "ignored an operation claim on %s: not signed with team %s's key", m.topic, team
                    )
                    continue
                found[str(m.topic).split("/")[2]] = float(body["started_s"])
    if not found:
        raise aiomqtt.MqttError("subscription ended")
    newest = max(found, key=lambda o: found[o])  # an old claim still retained never wins over a newer one
    return newest, found[newest]


async def until_finished(broker: BrokerAddress, op: str, team: str, vehicle: str, key: bytes | None) -> None:
    """Return once operation ``op``'s claim, signed with the team's ``key``, says ``finished`` (an
    ``offline`` ground station may come back and resume it: that is no end). Reconnects with back-off."""
    topic = ground_status_topic(op)
    backoff = Backoff(0.5)
    while True:
        try:
            async with broker.client(f"aoa-agent-{op}-{team}-{vehicle}-end", clean_session=True) as c:
                await c.subscribe(topic, qos=1)
                backoff.reset()
                async for m in c.messages:
                    if str(m.topic) == topic and _finished(topic, m.payload, team, key):
                        return
        except aiomqtt.MqttError:
            await backoff.wait()


def _finished(topic: str, payload: object, team: str, key: bytes | None) -> bool:
    raw = payload if isinstance(payload, (bytes, bytearray)) else str(payload).encode()
    try:
        body = json.loads(bytes(raw)[:MAX_PAYLOAD_BYTES])
    except (ValueError, RecursionError):
        return False
    if not isinstance(body, dict) or body.get("state") != "finished":
        return False
    return key is None or control_signed(key, topic, body, team)
