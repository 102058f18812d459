"""What the collector knows of an operation's reports, without the bus: every ToA message validated (a
rejection of any kind counted, the first ``MAX_STORED_REJECTIONS`` of each reason stored, the first few
logged), de-duplicated, stored, and the holes per vehicle. Pure but for the store: the collector
(``bus.collector``) feeds it what the broker brings and acknowledges after its transaction commits.

Validation, in order: the payload's size, QoS 1, the topic naming this operation and the payload's
vehicle, the team and vehicle (with its role) in the scenario, the stop within the missions', the
team's signature, the time within the operation, and physics (an explorer's DToA within its baseline to
the CR plus ten noise σ); then a repeat is a duplicate, a repeat that differs a conflict, and pulses per
vehicle and stop are capped.
"""

from __future__ import annotations

import collections
import enum
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from aoa_rescue.errors import AoaRescueError
from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.plan.scenario import Role, Scenario
from aoa_rescue.report import MAX_PAYLOAD_BYTES, RejectReason, ReportError, ToaReport, parse_toa_topic
from aoa_rescue.store import Store

__all__ = ["Outcome", "ReportIntake", "VehicleGaps"]

log = logging.getLogger(__name__)
C_M_PER_PS = 299_792_458.0e-12
MAX_STORED_REJECTIONS = 1000  # per reason; beyond it only the count grows
LOGGED_REJECTIONS = 10  # per reason; then one line every LOG_EVERY
LOG_EVERY = 1000
TIME_MARGIN_S = 120.0  # clock disagreement allowed between a vehicle's GNSS time and the ground's


class Outcome(enum.Enum):
    """What happened to one incoming message."""

    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"
    REJECTED = "rejected"


@dataclass(frozen=True)
class VehicleGaps:
    """One vehicle's reports that the ground has not got: by sequence range, with the stops around them."""

    team: str
    vehicle: str
    announced: int  # the vehicle's last sequence number, as it last said (or the highest one received)
    received: int
    ranges: tuple[tuple[int, int, int | None, int | None], ...]  # (first seq, last seq, stop before, after)

    @property
    def missing(self) -> int:
        """Reports the vehicle made that are not in the store."""
        return self.announced - self.received

    def to_json(self) -> dict[str, object]:
        """The ``gaps`` entry of ``run --json``."""
        return {
            "vehicle": f"{self.team}/{self.vehicle}",
            "announced": self.announced,
            "received": self.received,
            "missing": self.missing,
            "ranges": [
                {"seq": [a, b], "after_stop": s0, "before_stop": s1} for a, b, s0, s1 in self.ranges[:20]
            ],
        }


class ReportIntake:
    """The accepted reports of one operation and how each message fared (module docstring). ``now_s``:
    the operation's time now; ``counts``: the collector's counters, shared; ``on_event``: a logged
    rejection, for the event log."""

    def __init__(
        self,
        scenario: Scenario,
        store: Store,
        planned: Mapping[str, int],
        stop_range: Mapping[str, int],
        *,
        op: str,
        started_s: float,
        keys: Mapping[str, bytes],
        allow_unsigned: bool,
        now_s: Callable[[], float],
        counts: collections.Counter[str],
        on_event: Callable[[str, str], None],
    ) -> None:
        self.scenario, self.store, self.planned, self.stop_range = scenario, store, planned, stop_range
        self.op, self.started_s, self.keys, self.allow_unsigned = op, started_s, keys, allow_unsigned
        self._now_s, self.counts, self._on_event = now_s, counts, on_event
        self.roles = {(t.name, v.name): v.role for t, v in scenario.all_vehicles()}
        self._teams = {t.name: t for t in scenario.teams}
        self.cap = {(t.name, v.name): self._pulse_cap(t.name, v.role) for t, v in scenario.all_vehicles()}
        self._reports: dict[tuple[str, str, int, int], ToaReport] = {}
        self._by_seq: dict[tuple[str, str, int], ToaReport] = {}
        self._per_stop: collections.Counter[tuple[str, str, int]] = collections.Counter()
        self._cr_by_pulse: dict[tuple[str, int], ToaReport] = {}
        self._stored_rejections: collections.Counter[str] = collections.Counter(store.rejection_counts())
        for r in store.reports():
            self._remember(r)
        self.dirty = bool(self._reports)  # reports the last fusion did not have
        self.version = 0  # accepted reports so far (this process): an estimate never replaces a newer one
        self.counts["resumed"] = len(self._reports)

    def _pulse_cap(self, team: str, role: Role) -> int:
        """Most pulses a vehicle can hear at one stop: 4× the hover's for an explorer, all stops' for the CR."""
        t = self._teams[team]
        per_hover = 4 * math.ceil(t.hover_s / self.scenario.simulation.pulse_period_s) + 20
        return per_hover * (3 * self.stop_range.get(team, 1) if role is Role.CENTER else 1)

    @property
    def reports(self) -> list[ToaReport]:
        """Every accepted report."""
        return list(self._reports.values())

    def _remember(self, r: ToaReport) -> None:
        self._reports[r.key] = r
        self._by_seq[(r.team, r.vehicle, r.seq)] = r
        self._per_stop[(r.team, r.vehicle, r.stop)] += 1
        if r.role == Role.CENTER.value:
            self._cr_by_pulse[(r.team, r.pulse)] = r

    # --- one message ---------------------------------------------------------------------------------

    def handle(self, topic: str, payload: bytes, qos: int = 1) -> Outcome:
        """Validate and store one message from a ToA topic. Bad input of any kind is a counted rejection;
        only a failing store raises (and then nothing is acknowledged)."""
        try:
            r = self._validate(topic, payload, qos)
            dup = self._duplicate(r)
        except ReportError as exc:
            self._reject(topic, exc.reason, exc.detail, payload)
            return Outcome.REJECTED
        except Exception as exc:  # a validator bug must not stop collection: count it, say it loudly
            log.exception("collector: unexpected error on a message of %d bytes", len(payload))
            self._reject(topic, RejectReason.MALFORMED, f"unexpected {type(exc).__name__}", payload)
            return Outcome.REJECTED
        if dup:
            self.counts["duplicate"] += 1
            return Outcome.DUPLICATE
        if not self.store.add_report(r, payload=payload):
            raise AoaRescueError(f"store {self.store.path} and collector disagree on {r.key}")
        self._remember(r)
        self.version += 1
        self.counts["accepted"] += 1
        self.dirty = True
        return Outcome.ACCEPTED

    def _reject(self, topic: str, reason: RejectReason, detail: str, payload: bytes) -> None:
        key = f"rejected:{reason.value}"
        self.counts[key] += 1
        n = self.counts[key]
        if self._stored_rejections[reason.value] < MAX_STORED_REJECTIONS:
            self.store.add_rejection(topic, reason.value, detail, payload)
            self._stored_rejections[reason.value] += 1
        if n <= LOGGED_REJECTIONS or n % LOG_EVERY == 0:
            line = f"rejected report on {topic[:80]}: {reason.value}: {detail[:120]}" + (
                f" ({n} {reason.value} so far)" if n > LOGGED_REJECTIONS else ""
            )
            log.warning("%s", line)
            self._on_event("warning", line)

    def _validate(self, topic: str, payload: bytes, qos: int) -> ToaReport:
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise ReportError(RejectReason.TOO_LARGE, f"{len(payload)} bytes (at most {MAX_PAYLOAD_BYTES})")
        if qos == 0:
            raise ReportError(RejectReason.QOS, "reports travel at QoS 1")
        where = parse_toa_topic(topic)
        if where is None or where[0] != self.op:
            raise ReportError(RejectReason.OTHER_OPERATION, f"topic {topic[:80]!r} is not this operation's")
        r = ToaReport.from_json(payload)
        if r.op != self.op:
            raise ReportError(
                RejectReason.OTHER_OPERATION, f"report of operation {r.op!r}, this is {self.op!r}"
            )
        if where[1:] != (r.team, r.vehicle):
            raise ReportError(RejectReason.TOPIC_MISMATCH, f"payload names {r.team}/{r.vehicle}")
        if r.team not in self.planned:
            raise ReportError(RejectReason.UNKNOWN_TEAM, f"team {r.team!r} is not in the scenario")
        role = self.roles.get((r.team, r.vehicle))
        if role is None or role.value != r.role:
            raise ReportError(
                RejectReason.UNKNOWN_VEHICLE, f"{r.team}/{r.vehicle} ({r.role}) is not in the scenario"
            )
        if (role is Role.CENTER and r.stop != 0) or r.stop >= self.stop_range[r.team]:
            raise ReportError(
                RejectReason.STOP_RANGE, f"stop {r.stop} outside 0…{self.stop_range[r.team] - 1}"
            )
        key = self.keys.get(r.team)
        if key is None and not self.allow_unsigned:
            raise ReportError(
                RejectReason.UNSIGNED, f"no key for team {r.team} and unsigned reports not allowed"
            )
        r.check_signature(key)
        t = r.time_s
        now = self._now_s()
        if t is None or not self.started_s - TIME_MARGIN_S <= t <= now + TIME_MARGIN_S:
            raise ReportError(
                RejectReason.OUT_OF_TIME,
                f"time {r.time_utc} outside the operation (started {self.started_s:.0f}, now {now:.0f})",
            )
        self._check_physics(r)
        return r

    def _duplicate(self, r: ToaReport) -> bool:
        """True for an exact repeat; raises CONFLICT for a repeat that says something else, TOO_MANY past the cap."""
        old = self._reports.get(r.key) or self._by_seq.get((r.team, r.vehicle, r.seq))
        if old is not None:
            if old.measurement == r.measurement and old.seq == r.seq:
                return True
            raise ReportError(
                RejectReason.CONFLICT,
                f"{r.team}/{r.vehicle} stop {r.stop} pulse {r.pulse} seq {r.seq} differs from the stored "
                f"report (seq {old.seq}, stop {old.stop}, pulse {old.pulse})",
            )
        cap = self.cap[(r.team, r.vehicle)]
        if self._per_stop[(r.team, r.vehicle, r.stop)] >= cap:
            raise ReportError(
                RejectReason.TOO_MANY, f"{r.team}/{r.vehicle} stop {r.stop}: more than {cap} pulses"
            )
        return False

    def _check_physics(self, r: ToaReport) -> None:
        """|T_C − T_E| can never exceed the distance between the two receivers (plus 10 noise σ)."""
        if r.role != Role.EXPLORER.value:
            return
        cr = self._cr_by_pulse.get((r.team, r.pulse))
        if cr is None:
            return
        e, n, u = geodetic_to_enu(r.lat_deg, r.lon_deg, r.alt_m, cr.lat_deg, cr.lon_deg, cr.alt_m)
        baseline = math.sqrt(float(e) ** 2 + float(n) ** 2 + float(u) ** 2)
        team = self._teams[r.team]
        dtoa = abs(cr.toa_ps - r.toa_ps) * C_M_PER_PS
        if dtoa > baseline + 10 * team.dtoa_sigma_m:
            raise ReportError(
                RejectReason.IMPOSSIBLE_TOA,
                f"DToA {dtoa:.1f} m with pulse {r.pulse} exceeds the {baseline:.1f} m baseline",
            )

    def gaps(
        self, announced: Mapping[tuple[str, str], int], made: Mapping[tuple[str, str], int] | None = None
    ) -> list[VehicleGaps]:
        """Per scenario vehicle: what it said it made (``announced``, its status, or ``made`` when larger)
        against what is stored, and where the holes are. One pass over the stored sequence numbers."""
        seqs: dict[tuple[str, str], list[tuple[int, int]]] = collections.defaultdict(list)
        for (t, v, s), r in self._by_seq.items():
            seqs[(t, v)].append((s, r.stop))
        out = []
        for key in self.roles:
            mine = sorted(seqs.get(key, ()))
            top = max(announced.get(key, 0), (made or {}).get(key, 0), mine[-1][0] if mine else 0)
            ranges: list[tuple[int, int, int | None, int | None]] = []
            prev_seq: int = 0
            prev_stop: int | None = None
            for s, stop in [*mine, (top + 1, None)]:
                if s > prev_seq + 1:
                    ranges.append((prev_seq + 1, s - 1, prev_stop, stop))
                prev_seq, prev_stop = s, stop
            out.append(VehicleGaps(key[0], key[1], top, len(mine), tuple(ranges)))
        return out
