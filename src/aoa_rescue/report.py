"""The ToA report (schema v2): a frozen, self-validating value, its topics, JSON, HMAC signature and keys.

It lives outside ``bus/`` and ``fusion/`` so both use it without importing each other.

A :class:`Measurement` is what a vehicle's sensor produces: one pulse's time of arrival at one vehicle,
with where it was. A :class:`ToaReport` is that measurement as sent: stamped with the operation's id
``op`` (chosen by the ground when the operation starts) and the vehicle's sequence number ``seq``
(1, 2, 3 … per vehicle and operation, so the ground sees gaps), and signed. The HMAC covers every field
but ``sig``, the operation id included, so a report of an earlier operation cannot be made to fit a later
one. A measurement is identified by (team, vehicle, stop, pulse); a repeat is a duplicate, never a new
measurement, and a repeat with different content is a conflict. ``toa_ps`` is an integer number of
picoseconds in the team's synchronised time base. Every integer is range-checked here, so nothing
downstream (SQLite's 64-bit integers, the fusion) sees a value it cannot hold. See ``docs/reports.md``.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import json
import math
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from datetime import datetime
from typing import Any

from aoa_rescue.errors import AoaRescueError

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "SCHEMA_VERSION",
    "Measurement",
    "RejectReason",
    "ReportError",
    "ReportKeyError",
    "ToaReport",
    "control_sig",
    "control_signed",
    "estimate_topic",
    "ground_status_topic",
    "key_variable",
    "parse_toa_topic",
    "report_keys_from_env",
    "resend_topic",
    "sign_claim",
    "status_topic",
    "toa_topic",
]

SCHEMA_VERSION = 2
PREFIX = "aoa/v2"
MAX_PAYLOAD_BYTES = 2048  # a report is ~330 bytes; anything far larger is refused before it is parsed
MAX_STOP = 10_000
MAX_PULSE = 2**53 - 1  # exact in JSON numbers of any parser, and in SQLite's 64-bit integers
MAX_SEQ = 2**53 - 1
MAX_TOA_PS = 2**63 - 1
KEY_BYTES = 32
_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]{0,31}$")
_OP = re.compile(r"^[a-z0-9][a-z0-9-]{3,39}$")


class RejectReason(enum.Enum):
    """Why a message was refused (counted per reason by the collector)."""

    MALFORMED = "malformed"
    TOO_LARGE = "too_large"
    VERSION = "wrong_version"
    OTHER_OPERATION = "other_operation"
    OUT_OF_TIME = "outside_operation_time"
    UNKNOWN_TEAM = "unknown_team"
    UNKNOWN_VEHICLE = "unknown_vehicle"
    STOP_RANGE = "stop_out_of_range"
    PULSE_RANGE = "pulse_out_of_range"
    IMPOSSIBLE_TOA = "impossible_toa"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad_signature"
    TOPIC_MISMATCH = "topic_mismatch"
    CONFLICT = "conflicting_duplicate"
    TOO_MANY = "too_many_pulses"
    QOS = "qos0"


class ReportError(AoaRescueError):
    """A report that cannot be accepted, with the reason code."""

    def __init__(self, reason: RejectReason, detail: str) -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason.value}: {detail}")


class ReportKeyError(AoaRescueError):
    """A report key that is missing, malformed or shared between teams; names the variable."""


def toa_topic(op: str, team: str, vehicle: str) -> str:
    """``aoa/v2/<op>/<team>/<vehicle>/toa``."""
    return f"{PREFIX}/{op}/{team}/{vehicle}/toa"


def status_topic(op: str, team: str, vehicle: str) -> str:
    """``aoa/v2/<op>/<team>/<vehicle>/status`` (retained; last-will ``offline``)."""
    return f"{PREFIX}/{op}/{team}/{vehicle}/status"


def resend_topic(op: str, team: str, vehicle: str) -> str:
    """``aoa/v2/<op>/<team>/<vehicle>/resend``: the ground asks the vehicle's agent for reports again,
    ``{"first": SEQ, "last": SEQ, "id": NONCE, "t": GNSS_S, "sig": HMAC}`` (QoS 1)."""
    return f"{PREFIX}/{op}/{team}/{vehicle}/resend"


def estimate_topic(op: str, team: str) -> str:
    """``aoa/v2/<op>/<team>/estimate`` (retained)."""
    return f"{PREFIX}/{op}/{team}/estimate"


def ground_status_topic(op: str) -> str:
    """``aoa/v2/<op>/ground/status``: the driving ground station's claim on the operation (retained)."""
    return f"{PREFIX}/{op}/ground/status"


def control_sig(key: bytes, topic: str, body: dict[str, Any]) -> str:
    """HMAC-SHA256 (hex) of a control message (the ground's operation claim and resend requests, a vehicle's status):
    over its topic and its body without ``sig``/``sigs``, compact JSON with sorted keys, so a claim
    cannot be moved to another operation's topic nor a request to another vehicle's."""
    fields = {k: v for k, v in body.items() if k not in ("sig", "sigs")}
    data = json.dumps([topic, fields], sort_keys=True, separators=(",", ":")).encode()
    return hmac.new(key, data, hashlib.sha256).hexdigest()


def sign_claim(topic: str, body: dict[str, Any], keys: dict[str, bytes]) -> dict[str, Any]:
    """The claim with ``sigs``: one signature per team key (each team's agents hold only their own)."""
    return body | {"sigs": {team: control_sig(k, topic, body) for team, k in sorted(keys.items())}}


def control_signed(key: bytes, topic: str, body: dict[str, Any], team: str | None = None) -> bool:
    """True when ``body`` carries a valid signature for ``key``: ``sigs[team]`` (a claim) or ``sig``."""
    got = (
        body.get("sigs", {}).get(team)
        if team is not None and isinstance(body.get("sigs"), dict)
        else body.get("sig")
    )
    return isinstance(got, str) and hmac.compare_digest(control_sig(key, topic, body), got)


def parse_toa_topic(topic: str) -> tuple[str, str, str] | None:
    """(op, team, vehicle) of a ToA topic, or None."""
    parts = topic.split("/")
    if len(parts) == 6 and "/".join(parts[:2]) == PREFIX and parts[5] == "toa":
        return parts[2], parts[3], parts[4]
    return None


def _fail(detail: str, reason: RejectReason = RejectReason.MALFORMED) -> ReportError:
    return ReportError(reason, detail)


def _check_int(name: str, value: object, lo: int, hi: int, reason: RejectReason) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(f"{name} must be an integer, got {value!r:.40}")
    if not lo <= value <= hi:
        raise _fail(f"{name} {str(value)[:40]} outside [{lo}, {hi}]", reason)


@dataclass(frozen=True)
class Measurement:
    """One pulse's time of arrival at one vehicle, where it was (validated on construction)."""

    team: str
    vehicle: str
    role: str
    stop: int
    pulse: int
    toa_ps: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    time_utc: str

    def __post_init__(self) -> None:
        for name in ("team", "vehicle"):
            value = getattr(self, name)
            if not isinstance(value, str) or not _NAME.match(value):
                raise _fail(f"{name} {value!r:.40} is not a valid name")
        if self.role not in ("center", "explorer"):
            raise _fail(f"role {self.role!r:.40} is not 'center' or 'explorer'")
        _check_int("stop", self.stop, 0, MAX_STOP, RejectReason.STOP_RANGE)
        _check_int("pulse", self.pulse, 0, MAX_PULSE, RejectReason.PULSE_RANGE)
        _check_int("toa_ps", self.toa_ps, 1, MAX_TOA_PS, RejectReason.IMPOSSIBLE_TOA)
        for name, lo, hi in (
            ("lat_deg", -90.0, 90.0),
            ("lon_deg", -180.0, 180.0),
            ("alt_m", -500.0, 10_000.0),
        ):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
                or not lo <= value <= hi
            ):
                raise _fail(f"{name} {value!r:.40} is not a number in [{lo:g}, {hi:g}]")
        if self.time_s is None:
            raise _fail(f"time_utc {self.time_utc!r:.40} is not ISO 8601 with a time zone")

    @property
    def time_s(self) -> float | None:
        """``time_utc`` as seconds since the Unix epoch (None: not a zoned ISO 8601 time)."""
        if not isinstance(self.time_utc, str) or len(self.time_utc) > 40:
            return None
        try:
            t = datetime.fromisoformat(self.time_utc.replace("Z", "+00:00"))
        except ValueError:
            return None
        return None if t.tzinfo is None else t.timestamp()

    @property
    def key(self) -> tuple[str, str, int, int]:
        """The identity of the measurement."""
        return (self.team, self.vehicle, self.stop, self.pulse)


@dataclass(frozen=True)
class ToaReport(Measurement):
    """A measurement as sent on the bus: with its operation id, sequence number and signature."""

    op: str = field(kw_only=True)
    seq: int = field(kw_only=True)
    v: int = field(default=SCHEMA_VERSION, kw_only=True)
    sig: str | None = field(default=None, kw_only=True)

    def __post_init__(self) -> None:
        if self.v != SCHEMA_VERSION:
            raise _fail(f"schema version {self.v!r:.20}, expected {SCHEMA_VERSION}", RejectReason.VERSION)
        if not isinstance(self.op, str) or not _OP.match(self.op):
            raise _fail(f"op {self.op!r:.50} is not an operation id")
        _check_int("seq", self.seq, 1, MAX_SEQ, RejectReason.MALFORMED)
        if self.sig is not None and (not isinstance(self.sig, str) or len(self.sig) != 64):
            raise _fail("sig is not 64 hex digits")
        super().__post_init__()

    @classmethod
    def of(cls, m: Measurement, op: str, seq: int) -> ToaReport:
        """The report that carries ``m`` as the vehicle's ``seq``-th of operation ``op`` (unsigned)."""
        return cls(**{k: getattr(m, k) for k in Measurement.__dataclass_fields__}, op=op, seq=seq)

    @property
    def measurement(self) -> Measurement:
        """The measurement alone (what two reports must agree on to be duplicates)."""
        return Measurement(**{k: getattr(self, k) for k in Measurement.__dataclass_fields__})

    def _fields(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in Measurement.__dataclass_fields__}
        return d | {"op": self.op, "seq": self.seq, "v": self.v}

    def canonical(self) -> bytes:
        """The signed bytes: compact JSON of every field but ``sig``, keys sorted."""
        return json.dumps(self._fields(), sort_keys=True, separators=(",", ":")).encode()

    def signed(self, key: bytes) -> ToaReport:
        """A copy with ``sig`` = HMAC-SHA256(key, canonical) in hex."""
        sig = hmac.new(key, self.canonical(), hashlib.sha256).hexdigest()
        return ToaReport(**{**asdict(self), "sig": sig})

    def check_signature(self, key: bytes | None) -> None:
        """Raise unless the signature is valid for ``key`` (None: the operation allows unsigned reports)."""
        if key is None:
            return
        if self.sig is None:
            raise _fail("unsigned report for a team with a key", RejectReason.UNSIGNED)
        want = hmac.new(key, self.canonical(), hashlib.sha256).hexdigest()
        if not hmac.compare_digest(want, str(self.sig)):
            raise _fail("signature does not match", RejectReason.BAD_SIGNATURE)

    def to_json(self) -> bytes:
        """The wire payload."""
        d = self._fields()
        if self.sig is not None:
            d["sig"] = self.sig
        return json.dumps(d, sort_keys=True, separators=(",", ":")).encode()

    @classmethod
    def from_json(cls, payload: bytes | str) -> ToaReport:
        """Parse and validate a payload; raise :class:`ReportError` with the reason, whatever it holds."""
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise _fail(f"{len(payload)} bytes (at most {MAX_PAYLOAD_BYTES})", RejectReason.TOO_LARGE)
        try:
            d: Any = json.loads(payload)
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            raise _fail(f"not JSON: {str(exc)[:80]}") from None
        if not isinstance(d, dict):
            raise _fail("not a JSON object")
        if d.get("v", SCHEMA_VERSION) != SCHEMA_VERSION:
            raise _fail(f"schema version {d.get('v')!r:.20}, expected {SCHEMA_VERSION}", RejectReason.VERSION)
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        missing = known - set(d) - {"sig", "v"}
        if unknown or missing:
            raise _fail(f"fields: missing {sorted(missing)}, unknown {sorted(unknown)[:5]}"[:200])
        try:
            return cls(**d)
        except TypeError as exc:
            raise _fail(str(exc)[:200]) from None


def key_variable(team: str) -> str:
    """``AOA_REPORT_KEY_<TEAM>``: the team name upper-cased with ``-`` as ``_``."""
    return f"AOA_REPORT_KEY_{team.upper().replace('-', '_')}"


def parse_key(variable: str, value: str) -> bytes:
    """A report key: exactly 32 bytes written as 64 hex digits; the error names the variable."""
    text = value.strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES or len(text) != 2 * KEY_BYTES:
        raise ReportKeyError(f"${variable}: expected {2 * KEY_BYTES} hex digits ({KEY_BYTES} bytes)")
    return key


def report_keys_from_env(
    teams: Iterable[str], environ: Mapping[str, str] | None = None, *, required: bool
) -> dict[str, bytes]:
    """Each team's key from ``$AOA_REPORT_KEY_<TEAM>``; with ``required``, every team must have one.

    Two team names that map to one variable (``a-b`` and ``a_b``) are refused: they would share a key.
    """
    env = os.environ if environ is None else environ
    names = list(teams)
    by_var: dict[str, str] = {}
    for t in names:
        other = by_var.setdefault(key_variable(t), t)
        if other != t:
            raise ReportKeyError(
                f"teams {other!r} and {t!r} would share the key ${key_variable(t)}: rename one"
            )
    keys = {t: parse_key(key_variable(t), env[key_variable(t)]) for t in names if env.get(key_variable(t))}
    missing = [key_variable(t) for t in names if t not in keys]
    if required and missing:
        raise ReportKeyError(
            f"no report key in ${', $'.join(missing)} (64 hex digits each; or set bus.allow_unsigned = true "
            "in the scenario to accept unsigned reports)"
        )
    return keys
