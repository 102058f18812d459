"""The ToA report: validation, JSON round trip, signatures, topics; and the SQLite store."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import pytest

from aoa_rescue.bus.report import (
    RejectReason,
    ReportError,
    ToaReport,
    estimate_topic,
    parse_toa_topic,
    status_topic,
    toa_topic,
)
from aoa_rescue.store import Store

R = ToaReport("alpha", "er1", "explorer", 3, 17, 123456789012, 46.51, 6.63, 30.0, "2026-12-13T10:00:00Z")
KEY = b"k" * 32


def test_round_trip_and_identity() -> None:
    back = ToaReport.from_json(R.to_json())
    assert back == R and back.key == ("alpha", "er1", 3, 17)
    assert json.loads(R.to_json())["toa_ps"] == 123456789012  # an integer on the wire, never a float
    assert toa_topic("alpha", "er1") == "aoa/v1/alpha/er1/toa" and parse_toa_topic(toa_topic("a", "b")) == (
        "a",
        "b",
    )
    assert (
        status_topic("alpha", "cr") == "aoa/v1/alpha/cr/status"
        and estimate_topic("alpha") == "aoa/v1/alpha/estimate"
    )
    assert parse_toa_topic("aoa/v1/alpha/er1/status") is None


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"v": 2}, RejectReason.VERSION),
        ({"team": "Alpha!"}, RejectReason.MALFORMED),
        ({"role": "pilot"}, RejectReason.MALFORMED),
        ({"stop": -1}, RejectReason.STOP_RANGE),
        ({"pulse": 1.5}, RejectReason.MALFORMED),
        ({"toa_ps": 0}, RejectReason.IMPOSSIBLE_TOA),
        ({"toa_ps": 2**64}, RejectReason.IMPOSSIBLE_TOA),
        ({"lat_deg": 91.0}, RejectReason.MALFORMED),
        ({"alt_m": float("nan")}, RejectReason.MALFORMED),
        ({"time_utc": "yesterday"}, RejectReason.MALFORMED),
    ],
)
def test_bad_fields_are_rejected_with_a_reason(change: dict[str, object], reason: RejectReason) -> None:
    d = asdict(R) | change
    with pytest.raises(ReportError) as info:
        ToaReport(**d)  # type: ignore[arg-type]
    assert info.value.reason is reason


@pytest.mark.parametrize(
    ("payload", "needle"),
    [
        (b"{not json", "not JSON"),
        (b"[1, 2]", "not a JSON object"),
        (b'{"v": 1}', "missing"),
        (json.dumps(asdict(R) | {"extra": 1}).encode(), "unknown ['extra']"),
        (b'{"v": 9}', "schema version"),
    ],
)
def test_malformed_payloads(payload: bytes, needle: str) -> None:
    with pytest.raises(ReportError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        ToaReport.from_json(payload)


def test_signatures() -> None:
    s = R.signed(KEY)
    ToaReport.from_json(s.to_json()).check_signature(KEY)
    R.check_signature(None)
    with pytest.raises(ReportError) as info:
        R.check_signature(KEY)
    assert info.value.reason is RejectReason.UNSIGNED
    with pytest.raises(ReportError) as info:
        replace(s, toa_ps=s.toa_ps + 1).check_signature(KEY)
    assert info.value.reason is RejectReason.BAD_SIGNATURE
    with pytest.raises(ReportError):
        s.check_signature(b"x" * 32)


def test_store_unique_reopen_and_meta(tmp_path: Path) -> None:
    db = tmp_path / "s.db"
    with Store(db) as s:
        assert s.add_report(R) and not s.add_report(R)
        s.add_rejection("t", "malformed", "bad", b"x")
        s.add_estimate("alpha", {"bearing_deg": 1.0})
        s.set_meta("k", "v")
    with Store(db) as s:
        assert s.reports() == [R] and s.count() == 1
        assert s.rejection_counts() == {"malformed": 1} and s.estimates("alpha") == [{"bearing_deg": 1.0}]
        assert s.meta("k") == "v" and s.meta("missing") is None
        assert s.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    s = Store(db)
    with pytest.raises(RuntimeError, match="not open"):
        s.count()
    s.close()
