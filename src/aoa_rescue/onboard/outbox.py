"""The agent's durable outbox: every measurement is numbered, signed and committed to SQLite before it is
published, and stays there, acknowledged or not, until the operation is over.

One file per operation (``outbox-<op>-<team>-<vehicle>.db`` in the agent's data directory). WAL with
``synchronous=FULL``: a report the agent has handed to the publisher survives a power cut. On restart the
numbering continues after the highest sequence number stored, and every report not yet acknowledged by
the broker is published again (the collector drops a duplicate). The ground can ask for any stored range
again (:meth:`Outbox.range`).
"""

from __future__ import annotations

import sqlite3
from pathlib import Path
from types import TracebackType

from aoa_rescue.errors import AoaRescueError
from aoa_rescue.report import Measurement, ToaReport

__all__ = ["Outbox"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS reports (
    seq INTEGER PRIMARY KEY,
    stop INTEGER NOT NULL,
    body TEXT NOT NULL,
    acked INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
"""


class OutboxError(AoaRescueError):
    """The outbox cannot be written (a full disk): a measurement that cannot be kept must not be sent."""


class Outbox:
    """The durable outbox of one vehicle in one operation (module docstring)."""

    def __init__(self, path: Path, op: str, team: str, vehicle: str, key: bytes | None) -> None:
        self.path, self.op, self.team, self.vehicle, self.key = path, op, team, vehicle, key
        path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(path, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)
        for k, v in (("op", op), ("team", team), ("vehicle", vehicle)):
            got = self._db.execute("SELECT value FROM meta WHERE key = ?", (k,)).fetchone()
            if got is None:
                self._db.execute("INSERT INTO meta VALUES (?, ?)", (k, v))
            elif got[0] != v:
                raise ValueError(f"{path}: outbox of {k} {got[0]!r}, not {v!r}")
        row = self._db.execute("SELECT MAX(seq) FROM reports").fetchone()
        self.last_seq = int(row[0] or 0)

    def __enter__(self) -> Outbox:
        return self

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Close the file."""
        self._db.close()

    def add(self, m: Measurement) -> ToaReport:
        """Number and sign ``m`` as the next report, and commit it; only then may it be published."""
        r = ToaReport.of(m, self.op, self.last_seq + 1)
        r = r.signed(self.key) if self.key is not None else r
        try:
            self._db.execute(
                "INSERT INTO reports (seq, stop, body) VALUES (?, ?, ?)",
                (r.seq, r.stop, r.to_json().decode()),
            )
        except sqlite3.OperationalError as exc:
            raise OutboxError(f"cannot be written ({exc})") from None
        self.last_seq = r.seq
        return r

    def acked(self, seq: int) -> None:
        """The broker has it (PUBACK)."""
        self._db.execute("UPDATE reports SET acked = 1 WHERE seq = ?", (seq,))

    def last_stop(self) -> int:
        """The highest stop measured so far (−1: none): a restarted agent goes on from there."""
        row = self._db.execute("SELECT MAX(stop) FROM reports").fetchone()
        return -1 if row is None or row[0] is None else int(row[0])

    def unacked(self) -> list[ToaReport]:
        """Reports the broker never acknowledged, in order (to publish after a restart)."""
        rows = self._db.execute("SELECT body FROM reports WHERE acked = 0 ORDER BY seq").fetchall()
        return [ToaReport.from_json(b.encode()) for (b,) in rows]

    def range(self, first_seq: int, last_seq: int, limit: int = 10_000) -> list[ToaReport]:
        """Stored reports with ``first_seq ≤ seq ≤ last_seq`` (at most ``limit``), to send again."""
        rows = self._db.execute(
            "SELECT body FROM reports WHERE seq BETWEEN ? AND ? ORDER BY seq LIMIT ?",
            (first_seq, last_seq, limit),
        ).fetchall()
        return [ToaReport.from_json(b.encode()) for (b,) in rows]
