"""What the vehicles' retained statuses say: online or offline, the reports each made (``last_seq``), the
agent's health. A status counts only when its team's key signed it (a forged one would announce reports
that were never made and choose the ranges the ground asks for again); everything else is counted."""

from __future__ import annotations

import collections
import json
import logging
from collections.abc import Callable
from typing import Any

from aoa_rescue.gnsstime import GnssTime
from aoa_rescue.report import MAX_PAYLOAD_BYTES, control_signed

__all__ = ["StatusBook"]

log = logging.getLogger(__name__)

Key = tuple[str, str]  # (team, vehicle)
STATUS_OFF_AFTER_S = 10.0  # the statuses' GNSS time corrects the collector's clock beyond this


MEASURING_TRANSIENT = frozenset({"no mission downloaded", "not in an operation"})
# … an agent between operations or re-downloading its mission (after every re-plan): said as info; one
# that stays so is refused at the start (``ground.commands``) or said on evidence in flight (``inflight``)


class StatusBook:
    """Every vehicle's last status (module docstring); counts go into the collector's ``counts``."""

    def __init__(
        self,
        keys: dict[str, bytes],
        allow_unsigned: bool,
        counts: collections.Counter[str],
        on_event: Callable[[str, str], None],
    ) -> None:
        self.keys, self.allow_unsigned, self.counts, self.on_event = keys, allow_unsigned, counts, on_event
        self.state: dict[Key, str] = {}
        self.health: dict[Key, str] = {}
        self.fields: dict[Key, dict[str, str]] = {}  # the last signed health, field by field
        self.announced: dict[Key, int] = {}
        # the agents' GNSS time in their live statuses: a broker's latency (times a simulation's speed-up)
        # is in it, so only an offset the collector's window would notice corrects its clock
        self.gnss = GnssTime(off_after_s=STATUS_OFF_AFTER_S)

    def take(
        self, topic: str, key: Key, payload: bytes, max_seq: int, live_at_s: float | None = None
    ) -> None:
        """One message on a known vehicle's status topic; ``max_seq``: more reports than it could make;
        ``live_at_s``: the ground's clock when a live (not retained) status arrived, whose GNSS time
        ``t`` then says how far off that clock is."""
        body = self._body(topic, key, payload)
        if body is None:
            return
        t = body.get("t")
        if live_at_s is not None and isinstance(t, (int, float)) and not isinstance(t, bool):
            said = self.gnss.take(key, float(t), live_at_s)
            if said is not None:
                log.warning("%s", said)
                self.on_event("warning", said)
        state = str(body["state"])[:20]
        seq = body.get("last_seq")
        if isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq <= max_seq:
            self.announced[key] = max(seq, self.announced.get(key, 0))
        elif seq is not None:
            self.counts["rejected:status_seq"] += 1
        if self.state.get(key) != state:
            log.info("%s/%s is %s", key[0], key[1], state)
            self.on_event("error" if state == "offline" else "info", f"{key[0]}/{key[1]} is {state}")
        self.state[key] = state
        health = body.get("health")
        if isinstance(health, dict):
            self.fields[key] = {str(k)[:20]: str(v)[:60] for k, v in list(health.items())[:8]}
            text = ", ".join(f"{str(k)[:20]}: {str(v)[:60]}" for k, v in sorted(health.items(), key=str)[:5])
            if self.health.get(key) != text:
                bad = any(  # "mission" is a name, not a state; a download under way is not a fault
                    str(v) != "ok" and not (k == "measuring" and v in MEASURING_TRANSIENT)
                    for k, v in health.items()
                    if k != "mission"
                )
                self.on_event("warning" if bad else "info", f"{key[0]}/{key[1]} {text}")
            self.health[key] = text

    def measuring(self, key: Key, mission: str | None = None) -> str:
        """What the vehicle's agent says of its measuring: "ok", its reason, or why nothing is known;
        with ``mission`` (the uploaded mission's fingerprint), "ok" only if the agent downloaded that one."""
        if self.state.get(key) != "online":
            return (
                "agent offline"
                if key in self.state
                else "no agent in this operation (not running, or on another team key?)"
            )
        fields = self.fields.get(key, {})
        said = fields.get("measuring", "agent gave no readiness")
        if said == "ok" and mission is not None and fields.get("mission") != mission:
            return f"its mission ({fields.get('mission', 'none')}) is not the one uploaded ({mission})"
        return said

    def _body(self, topic: str, key: Key, payload: bytes) -> dict[str, Any] | None:
        """The status parsed and checked, or None (and counted): a cleared retained message, malformed,
        or not signed with its team's key."""
        if not payload:
            self.counts["ignored:status_cleared"] += 1  # how MQTT clears a retained message
            return None
        try:
            body = json.loads(payload[:MAX_PAYLOAD_BYTES])
        except (ValueError, TypeError, RecursionError):
            body = None
        if not isinstance(body, dict) or not isinstance(body.get("state"), str):
            self.counts["rejected:status_malformed"] += 1
            return None
        team_key = self.keys.get(key[0])
        if team_key is not None and not control_signed(team_key, topic, body):
            self.counts["rejected:status_unsigned" if "sig" not in body else "rejected:status_forged"] += 1
            if self.counts["rejected:status_unsigned"] + self.counts["rejected:status_forged"] in (
                1,
                100,
                10_000,
            ):
                log.warning("%s/%s: a status not signed with its team's key, ignored", *key)
            return None
        if team_key is None and not self.allow_unsigned:
            self.counts["rejected:status_unsigned"] += 1
            return None
        return body
