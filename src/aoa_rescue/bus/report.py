"""The ToA report (schema v1): a frozen, self-validating value, its topics, JSON and HMAC signature.

A report is identified by (team, vehicle, stop, pulse); a repeat is a duplicate, never a new measurement.
``toa_ps`` is an integer number of picoseconds in the team's synchronised time base (a float of seconds
since the epoch resolves only ~200 ns, i.e. 60 m of path). The CR hovers at one point for the whole
schedule and reports ``stop = 0``; CR and ER reports pair on ``pulse``. See ``docs/reports.md``.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import json
import math
import re
from dataclasses import asdict, dataclass
from datetime import datetime
from typing import Any

from ..errors import AoaRescueError

__all__ = [
    "SCHEMA_VERSION",
    "RejectReason",
    "ReportError",
    "ToaReport",
    "estimate_topic",
    "parse_toa_topic",
    "status_topic",
    "toa_topic",
]

SCHEMA_VERSION = 1
PREFIX = "aoa/v1"
_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]{0,31}$")
MAX_TOA_PS = 2**63 - 1


class RejectReason(enum.Enum):
    """Why a report was refused (counted per reason by the collector)."""

    MALFORMED = "malformed"
    VERSION = "wrong_version"
    UNKNOWN_TEAM = "unknown_team"
    UNKNOWN_VEHICLE = "unknown_vehicle"
    STOP_RANGE = "stop_out_of_range"
    IMPOSSIBLE_TOA = "impossible_toa"
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad_signature"
    TOPIC_MISMATCH = "topic_mismatch"


class ReportError(AoaRescueError):
    """A report that cannot be accepted, with the reason code."""

    def __init__(self, reason: RejectReason, detail: str) -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason.value}: {detail}")


def toa_topic(team: str, vehicle: str) -> str:
    """``aoa/v1/<team>/<vehicle>/toa``."""
    return f"{PREFIX}/{team}/{vehicle}/toa"


def status_topic(team: str, vehicle: str) -> str:
    """``aoa/v1/<team>/<vehicle>/status`` (retained; last-will ``offline``)."""
    return f"{PREFIX}/{team}/{vehicle}/status"


def estimate_topic(team: str) -> str:
    """``aoa/v1/<team>/estimate`` (retained)."""
    return f"{PREFIX}/{team}/estimate"


def parse_toa_topic(topic: str) -> tuple[str, str] | None:
    """(team, vehicle) of a ToA topic, or None."""
    parts = topic.split("/")
    if len(parts) == 5 and "/".join(parts[:2]) == PREFIX and parts[4] == "toa":
        return parts[2], parts[3]
    return None


def _fail(detail: str, reason: RejectReason = RejectReason.MALFORMED) -> ReportError:
    return ReportError(reason, detail)


@dataclass(frozen=True)
class ToaReport:
    """One pulse's time of arrival at one vehicle (validated on construction)."""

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
    v: int = SCHEMA_VERSION
    sig: str | None = None

    def __post_init__(self) -> None:
        if self.v != SCHEMA_VERSION:
            raise _fail(f"schema version {self.v!r}, expected {SCHEMA_VERSION}", RejectReason.VERSION)
        for name in ("team", "vehicle"):
            value = getattr(self, name)
            if not isinstance(value, str) or not _NAME.match(value):
                raise _fail(f"{name} {value!r} is not a valid name")
        if self.role not in ("center", "explorer"):
            raise _fail(f"role {self.role!r} is not 'center' or 'explorer'")
        for name in ("stop", "pulse", "toa_ps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise _fail(f"{name} must be an integer, got {value!r}")
        if self.stop < 0 or self.pulse < 0:
            raise _fail(f"stop and pulse must be ≥ 0, got {self.stop}, {self.pulse}", RejectReason.STOP_RANGE)
        if not 0 < self.toa_ps <= MAX_TOA_PS:
            raise _fail(f"toa_ps {self.toa_ps} is not a positive 64-bit time", RejectReason.IMPOSSIBLE_TOA)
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
                raise _fail(f"{name} {value!r} is not a number in [{lo:g}, {hi:g}]")
        try:
            datetime.fromisoformat(self.time_utc.replace("Z", "+00:00"))
        except (AttributeError, ValueError):
            raise _fail(f"time_utc {self.time_utc!r} is not ISO 8601") from None

    @property
    def key(self) -> tuple[str, str, int, int]:
        """The identity of the measurement."""
        return (self.team, self.vehicle, self.stop, self.pulse)

    def _fields(self) -> dict[str, Any]:
        return {
            "alt_m": self.alt_m,
            "lat_deg": self.lat_deg,
            "lon_deg": self.lon_deg,
            "pulse": self.pulse,
            "role": self.role,
            "stop": self.stop,
            "team": self.team,
            "time_utc": self.time_utc,
            "toa_ps": self.toa_ps,
            "v": self.v,
            "vehicle": self.vehicle,
        }

    def canonical(self) -> bytes:
        """The signed bytes: compact JSON of every field but ``sig``, keys sorted."""
        return json.dumps(self._fields(), sort_keys=True, separators=(",", ":")).encode()

    def signed(self, key: bytes) -> ToaReport:
        """A copy with ``sig`` = HMAC-SHA256(key, canonical) in hex."""
        sig = hmac.new(key, self.canonical(), hashlib.sha256).hexdigest()
        return ToaReport(**{**asdict(self), "sig": sig})

    def check_signature(self, key: bytes | None) -> None:
        """Raise unless the signature is valid for ``key`` (no key configured: always fine)."""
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
        """Parse and validate a payload; raise :class:`ReportError` with the reason."""
        try:
            d: Any = json.loads(payload)
        except (ValueError, UnicodeDecodeError) as exc:
            raise _fail(f"not JSON: {exc}") from None
        if not isinstance(d, dict):
            raise _fail("not a JSON object")
        if d.get("v", SCHEMA_VERSION) != SCHEMA_VERSION:
            raise _fail(f"schema version {d.get('v')!r}, expected {SCHEMA_VERSION}", RejectReason.VERSION)
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        missing = known - set(d) - {"sig", "v"}
        if unknown or missing:
            raise _fail(f"fields: missing {sorted(missing)}, unknown {sorted(unknown)}")
        try:
            return cls(**d)
        except TypeError as exc:
            raise _fail(str(exc)) from None
