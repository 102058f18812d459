"""SQLite persistence (WAL, ``synchronous=FULL``): every accepted report, rejections with their reason, estimates.

Reports are unique on (team, vehicle, stop, pulse) and on (team, vehicle, seq): inserting a repeat returns
False and changes nothing, so a collector restarted on the same file resumes without counting anything
twice. A committed transaction is on disk (FULL syncs the WAL at each commit), which is what lets the
collector acknowledge a report to the broker only after it is stored. Rejections keep at most
``MAX_DETAIL`` characters of detail and ``MAX_PAYLOAD`` bytes of payload, so a flood cannot fill the disk
through them; the caller decides how many rows to keep.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Any

from aoa_rescue.errors import AoaRescueError
from aoa_rescue.report import ToaReport

__all__ = ["Store", "StoreError"]

STORE_VERSION = "2"
MAX_DETAIL = 200
MAX_PAYLOAD = 512


class StoreError(AoaRescueError):
    """A file that is not an operation store of this version, or cannot be opened."""


_SCHEMA = """
CREATE TABLE IF NOT EXISTS reports (
    team TEXT NOT NULL, vehicle TEXT NOT NULL, stop INTEGER NOT NULL, pulse INTEGER NOT NULL,
    role TEXT NOT NULL, toa_ps INTEGER NOT NULL, lat_deg REAL NOT NULL, lon_deg REAL NOT NULL,
    alt_m REAL NOT NULL, time_utc TEXT NOT NULL, received_s REAL NOT NULL, payload TEXT NOT NULL,
    op TEXT NOT NULL, seq INTEGER NOT NULL,
    PRIMARY KEY (team, vehicle, stop, pulse), UNIQUE (team, vehicle, seq)
);
CREATE TABLE IF NOT EXISTS rejections (
    id INTEGER PRIMARY KEY, received_s REAL NOT NULL, topic TEXT NOT NULL, reason TEXT NOT NULL,
    detail TEXT NOT NULL, payload BLOB
);
CREATE TABLE IF NOT EXISTS estimates (
    id INTEGER PRIMARY KEY, team TEXT NOT NULL, received_s REAL NOT NULL, body TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


class Store:
    """One SQLite file; open with ``with Store(path) as s:``."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._db: sqlite3.Connection | None = None

    def open(self) -> Store:
        """Open (creating the schema if needed)."""
        if self._db is not None:
            raise RuntimeError(f"store {self.path} is already open")
        if str(self.path) != ":memory:":
            self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False)
            db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=FULL")
            tables = {n for (n,) in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
            if tables and "reports" in tables:
                cols = {c[1] for c in db.execute("PRAGMA table_info(reports)")}
                if "seq" not in cols:
                    db.close()
                    raise StoreError(f"{self.path}: an operation store of schema v1 (aoa-rescue < 0.2)")
            elif tables and "meta" not in tables:
                db.close()
                raise StoreError(f"{self.path}: not an aoa-rescue operation store")
            db.executescript(_SCHEMA)
            db.execute("INSERT OR IGNORE INTO meta VALUES ('store_version', ?)", (STORE_VERSION,))
        except sqlite3.OperationalError as exc:  # a full disk, a read-only file: not the file's fault
            raise StoreError(f"{self.path}: cannot be written ({exc})") from None
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: not an aoa-rescue operation store ({exc})") from None
        self._db = db
        return self

    def close(self) -> None:
        """Close; idempotent."""
        if self._db is not None:
            self._db.close()
            self._db = None

    def __enter__(self) -> Store:
        return self.open()

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def db(self) -> sqlite3.Connection:
        """The connection (raises if closed)."""
        if self._db is None:
            raise RuntimeError(f"store {self.path} is not open")
        return self._db

    def _write(self, sql: str, params: tuple[Any, ...] = ()) -> sqlite3.Cursor:
        """Execute a statement that writes; a disk that is full (or gone read-only) is a
        :class:`StoreError` naming the file, not a traceback."""
        try:
            return self.db.execute(sql, params)
        except sqlite3.OperationalError as exc:
            raise StoreError(f"{self.path}: cannot be written ({exc})") from None

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        """One durable transaction: everything inside is on disk when the block ends (or nothing is)."""
        self._write("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            with contextlib.suppress(sqlite3.Error):  # a failed COMMIT or write may have ended it already
                self.db.execute("ROLLBACK")
            raise
        self._write("COMMIT")

    def add_report(self, r: ToaReport, received_s: float | None = None, payload: bytes | None = None) -> bool:
        """Insert a report (with the payload as received, if given); False if its (team, vehicle, stop, pulse)
        or its (team, vehicle, seq) is already stored."""
        cur = self._write(
            "INSERT OR IGNORE INTO reports VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (
                r.team,
                r.vehicle,
                r.stop,
                r.pulse,
                r.role,
                r.toa_ps,
                r.lat_deg,
                r.lon_deg,
                r.alt_m,
                r.time_utc,
                time.time() if received_s is None else received_s,
                (payload or r.to_json()).decode(),
                r.op,
                r.seq,
            ),
        )
        return cur.rowcount == 1

    def add_rejection(self, topic: str, reason: str, detail: str, payload: bytes) -> None:
        """Record a refused message (topic and detail cut to ``MAX_DETAIL`` characters, payload to
        ``MAX_PAYLOAD`` bytes)."""
        self._write(
            "INSERT INTO rejections (received_s, topic, reason, detail, payload) VALUES (?,?,?,?,?)",
            (time.time(), topic[:MAX_DETAIL], reason, detail[:MAX_DETAIL], payload[:MAX_PAYLOAD]),
        )

    def add_estimate(self, team: str, body: dict[str, Any]) -> None:
        """Record an estimate (the JSON published on the estimate topic)."""
        self._write(
            "INSERT INTO estimates (team, received_s, body) VALUES (?,?,?)",
            (team, time.time(), json.dumps(body, sort_keys=True)),
        )

    def reports(self, team: str | None = None) -> list[ToaReport]:
        """Stored reports in arrival order (all teams, or one)."""
        q = "SELECT payload FROM reports" + (" WHERE team = ?" if team else "") + " ORDER BY rowid"
        return [ToaReport.from_json(p) for (p,) in self.db.execute(q, (team,) if team else ())]

    def rejection_counts(self) -> dict[str, int]:
        """Rejections per reason."""
        return dict(self.db.execute("SELECT reason, COUNT(*) FROM rejections GROUP BY reason").fetchall())

    def estimates(self, team: str | None = None) -> list[dict[str, Any]]:
        """Stored estimates in order."""
        q = "SELECT body FROM estimates" + (" WHERE team = ?" if team else "") + " ORDER BY id"
        return [json.loads(b) for (b,) in self.db.execute(q, (team,) if team else ())]

    def set_meta(self, key: str, value: str) -> None:
        """Remember a value (the scenario text, the planned stops) for replay."""
        self._write("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))

    def meta(self, key: str) -> str | None:
        """A remembered value, or None."""
        row = self.db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return None if row is None else str(row[0])

    def meta_items(self, prefix: str) -> list[tuple[str, str]]:
        """Every remembered (key, value) whose key starts with ``prefix``, by key."""
        rows = self.db.execute(
            "SELECT key, value FROM meta WHERE substr(key, 1, ?) = ? ORDER BY key", (len(prefix), prefix)
        )
        return [(str(k), str(v)) for k, v in rows]

    def is_empty(self) -> bool:
        """True when the store holds no report, rejection nor estimate."""
        return all(
            self.db.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] == 0
            for t in ("reports", "rejections", "estimates")
        )

    def count(self) -> int:
        """Number of stored reports."""
        return int(self.db.execute("SELECT COUNT(*) FROM reports").fetchone()[0])
