"""The ToA report: validation, JSON round trip, signatures, topics; and the SQLite store."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import pytest

from aoa_rescue.report import (
    RejectReason,
    ReportError,
    ReportKeyError,
    ToaReport,
    estimate_topic,
    parse_toa_topic,
    report_keys_from_env,
    status_topic,
    toa_topic,
)
from aoa_rescue.store import Store, StoreError

OP = "20261213-100000-abcdef"
R = ToaReport(
    "alpha", "er1", "explorer", 3, 17, 123456789012, 46.51, 6.63, 30.0, "2026-12-13T10:00:00Z", op=OP, seq=5
)
KEY = b"k" * 32


def test_round_trip_and_identity() -> None:
    back = ToaReport.from_json(R.to_json())
    assert back == R and back.key == ("alpha", "er1", 3, 17)
    assert json.loads(R.to_json())["toa_ps"] == 123456789012  # an integer on the wire, never a float
    assert toa_topic(OP, "alpha", "er1") == f"aoa/v2/{OP}/alpha/er1/toa"
    assert parse_toa_topic(toa_topic(OP, "a", "b")) == (OP, "a", "b")
    assert (
        status_topic(OP, "alpha", "cr") == f"aoa/v2/{OP}/alpha/cr/status"
        and estimate_topic(OP, "alpha") == f"aoa/v2/{OP}/alpha/estimate"
    )
    assert parse_toa_topic(f"aoa/v2/{OP}/alpha/er1/status") is None
    assert parse_toa_topic("aoa/v1/alpha/er1/toa") is None
    assert R.time_s == 1797156000.0 and R.measurement.key == R.key


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"v": 1}, RejectReason.VERSION),
        ({"op": "Not An Op"}, RejectReason.MALFORMED),
        ({"seq": 0}, RejectReason.MALFORMED),
        ({"seq": 2**53}, RejectReason.MALFORMED),
        (
            {"pulse": 2**63},
            RejectReason.PULSE_RANGE,
        ),  # issue 19 §9: it was labelled a stop  # SQLite's INTEGER would overflow
        ({"stop": 10**6}, RejectReason.STOP_RANGE),
        ({"time_utc": "2026-12-13T10:00:00"}, RejectReason.MALFORMED),  # no time zone
        ({"sig": "00"}, RejectReason.MALFORMED),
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
        (b'{"v": 2}', "missing"),
        (b"[" * 5000 + b"]" * 5000, "too_large"),
        (b"[" * 1000 + b"]" * 1000, "not JSON"),  # RecursionError inside json
        (b'{"v": 2, "pulse": ' + b"9" * 1500 + b"}", "missing"),  # a 1500-digit integer parses, then fails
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


def test_the_signature_covers_the_operation_and_the_sequence() -> None:
    s = R.signed(KEY)
    for change in ({"op": "20261214-100000-abcdef"}, {"seq": 6}):
        with pytest.raises(ReportError) as info:
            replace(s, **change).check_signature(KEY)  # type: ignore[arg-type]
        assert info.value.reason is RejectReason.BAD_SIGNATURE


def test_report_keys_are_32_bytes_and_never_shared() -> None:
    good = "ab" * 32
    assert report_keys_from_env(["alpha"], {"AOA_REPORT_KEY_ALPHA": good}, required=True) == {
        "alpha": bytes.fromhex(good)
    }
    for bad in ("ab" * 16, "zz" * 32, "ab" * 33):
        with pytest.raises(ReportKeyError, match=r"\$AOA_REPORT_KEY_ALPHA: expected 64 hex digits"):
            report_keys_from_env(["alpha"], {"AOA_REPORT_KEY_ALPHA": bad}, required=False)
    with pytest.raises(ReportKeyError, match=r"no report key in \$AOA_REPORT_KEY_BRAVO"):
        report_keys_from_env(["alpha", "bravo"], {"AOA_REPORT_KEY_ALPHA": good}, required=True)
    assert report_keys_from_env(["alpha"], {}, required=False) == {}
    with pytest.raises(ReportKeyError, match="'a-b' and 'a_b' would share"):
        report_keys_from_env(["a-b", "a_b"], {"AOA_REPORT_KEY_A_B": good}, required=True)


def test_a_file_that_is_not_a_store_is_refused(tmp_path: Path) -> None:
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not SQLite" * 100)
    with pytest.raises(StoreError, match="not an aoa-rescue operation store"):
        Store(junk).open()
    other = tmp_path / "other.db"
    import sqlite3

    with sqlite3.connect(other) as db:
        db.execute("CREATE TABLE t (x)")
    with pytest.raises(StoreError, match="not an aoa-rescue operation store"):
        Store(other).open()
