"""The durable job journal of one robot: SQLite in the service's state directory.

A job is written (and committed with ``synchronous=FULL``) *before* the
service replies "accepted", so an accepted job survives a crash, a SIGKILL
or a power cut, and a restarted service resumes it (DESIGN.md §9).

Life of a job: ``queued`` → ``active`` → ``done`` | ``failed``. The order of
the queue is the order of acceptance. While a job is active its ``stage``
records how far it got (``to_pick``, ``grasp``, ``to_place``, ``release``)
so that a resumed job does not grasp twice: a job that had already closed
the gripper resumes at ``to_place``.

Submitting is idempotent: the same ``job_id`` with the same content (pick,
place) is answered with the job as it stands; the same id with other content
raises :class:`JobConflictError`.

All calls are synchronous and meant for the service's event-loop thread
only (the connection refuses other threads). A commit is a few hundred
microseconds on a local disk; jobs arrive seconds apart, so this does not
disturb the tick.
"""

from __future__ import annotations

import sqlite3
import time
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from types import TracebackType

from spp_service.errors import ServiceError
from spp_service.service.messages import JobStatus

#: File name of the journal inside the state directory.
JOURNAL_FILE = "jobs.sqlite3"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq      INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id   TEXT NOT NULL UNIQUE,
    pick     TEXT NOT NULL,
    place    TEXT NOT NULL,
    status   TEXT NOT NULL CHECK (status IN ('queued', 'active', 'done', 'failed')),
    stage    TEXT,
    reason   TEXT,
    created  REAL NOT NULL,
    updated  REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_open ON jobs (status, seq);
CREATE TABLE IF NOT EXISTS flags (
    name     TEXT PRIMARY KEY,
    value    TEXT NOT NULL,
    updated  REAL NOT NULL
);
"""


class Stage(StrEnum):
    """How far an active job got (resumption point after a restart)."""

    TO_PICK = "to_pick"
    GRASP = "grasp"
    TO_PLACE = "to_place"
    RELEASE = "release"


class JobConflictError(ServiceError):
    """The job_id is already taken by a job with other content."""


@dataclass(frozen=True)
class JobRecord:
    """One job as the journal holds it. Times are Unix seconds."""

    job_id: str
    pick: str
    place: str
    status: JobStatus
    stage: Stage | None
    reason: str | None
    created: float
    updated: float


@dataclass(frozen=True)
class Submitted:
    """Result of :meth:`Journal.submit`.

    ``position`` is the job's place among the unfinished jobs (0 = active or
    runs next); finished jobs (a re-submit of a done job) report 0.
    ``new`` is False for an idempotent re-submit.
    """

    record: JobRecord
    position: int
    new: bool


class Journal:
    """The job journal in ``<state_dir>/jobs.sqlite3``; a context manager.

    Raises ServiceError when the state directory or the database cannot be used.
    """

    def __init__(self, state_dir: str | Path) -> None:
        self.path = Path(state_dir) / JOURNAL_FILE
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db: sqlite3.Connection | None = sqlite3.connect(
                self.path, isolation_level=None, timeout=5.0
            )
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
        except (OSError, sqlite3.Error) as exc:
            raise ServiceError(f"cannot open job journal {str(self.path)!r}: {exc}") from exc

    # --- life cycle ---------------------------------------------------------------

    def close(self) -> None:
        """Close the database; idempotent."""
        db, self._db = self._db, None
        if db is not None:
            db.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def db(self) -> sqlite3.Connection:
        if self._db is None:
            raise ServiceError(f"job journal {str(self.path)!r} is closed")
        return self._db

    # --- queries ------------------------------------------------------------------

    @staticmethod
    def _record(row: tuple[str, str, str, str, str | None, str | None, float, float]) -> JobRecord:
        job_id, pick, place, status, stage, reason, created, updated = row
        return JobRecord(
            job_id=job_id,
            pick=pick,
            place=place,
            status=JobStatus(status),
            stage=Stage(stage) if stage is not None else None,
            reason=reason,
            created=created,
            updated=updated,
        )

    _COLUMNS = "job_id, pick, place, status, stage, reason, created, updated"

    def get(self, job_id: str) -> JobRecord | None:
        """The job with this id, or None."""
        row = self.db.execute(
            f"SELECT {self._COLUMNS} FROM jobs WHERE job_id = ?", (job_id,)
        ).fetchone()
        return self._record(row) if row is not None else None

    def unfinished(self) -> list[JobRecord]:
        """Active and queued jobs: the active one(s) first, then the queue in order."""
        rows = self.db.execute(
            f"SELECT {self._COLUMNS} FROM jobs WHERE status IN ('active', 'queued') "
            "ORDER BY status = 'queued', seq"
        ).fetchall()
        return [self._record(r) for r in rows]

    def recent(self, limit: int = 20) -> list[JobRecord]:
        """The last ``limit`` finished jobs, newest first."""
        rows = self.db.execute(
            f"SELECT {self._COLUMNS} FROM jobs WHERE status IN ('done', 'failed') "
            "ORDER BY seq DESC LIMIT ?",
            (limit,),
        ).fetchall()
        return [self._record(r) for r in rows]

    def position(self, job_id: str) -> int:
        """Place of a waiting job in the queue, 0 = runs next (DESIGN.md §8: the active
        job does not count); 0 for the active job and for finished ones."""
        waiting = (r for r in self.unfinished() if r.status is JobStatus.QUEUED)
        for i, record in enumerate(waiting):
            if record.job_id == job_id:
                return i
        return 0

    def get_flag(self, name: str) -> str | None:
        """A durable flag (e.g. the latched e-stop and its reason), or None when clear."""
        row = self.db.execute("SELECT value FROM flags WHERE name = ?", (name,)).fetchone()
        return str(row[0]) if row is not None else None

    def set_flag(self, name: str, value: str | None) -> None:
        """Set (a string) or clear (None) a durable flag; committed before returning."""
        try:
            if value is None:
                self.db.execute("DELETE FROM flags WHERE name = ?", (name,))
            else:
                self.db.execute(
                    "INSERT INTO flags (name, value, updated) VALUES (?, ?, ?) "
                    "ON CONFLICT (name) DO UPDATE SET value = excluded.value, "
                    "updated = excluded.updated",
                    (name, value, time.time()),
                )
        except sqlite3.Error as exc:
            raise ServiceError(f"job journal write failed for flag {name!r}: {exc}") from exc

    # --- changes ------------------------------------------------------------------

    def submit(self, job_id: str, pick: str, place: str) -> Submitted:
        """Journal a new job as ``queued`` (committed before returning).

        Raises JobConflictError if ``job_id`` exists with another pick/place.
        """
        now = time.time()
        db = self.db
        try:
            db.execute("BEGIN IMMEDIATE")
            row = db.execute(
                f"SELECT {self._COLUMNS} FROM jobs WHERE job_id = ?", (job_id,)
            ).fetchone()
            if row is None:
                db.execute(
                    "INSERT INTO jobs (job_id, pick, place, status, created, updated) "
                    "VALUES (?, ?, ?, 'queued', ?, ?)",
                    (job_id, pick, place, now, now),
                )
            db.execute("COMMIT")
        except sqlite3.Error as exc:
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise ServiceError(f"job journal write failed for job {job_id!r}: {exc}") from exc
        if row is not None:
            existing = self._record(row)
            if (existing.pick, existing.place) != (pick, place):
                raise JobConflictError(
                    f"job_id {job_id!r} was already accepted as pick={existing.pick!r} "
                    f"place={existing.place!r}, not pick={pick!r} place={place!r}"
                )
            return Submitted(existing, self.position(job_id), new=False)
        record = self.get(job_id)
        assert record is not None  # just committed
        return Submitted(record, self.position(job_id), new=True)

    def _update(self, job_id: str, sql: str, args: tuple[object, ...]) -> JobRecord:
        try:
            cur = self.db.execute(
                f"UPDATE jobs SET {sql}, updated = ? WHERE job_id = ?",
                (*args, time.time(), job_id),
            )
        except sqlite3.Error as exc:
            raise ServiceError(f"job journal write failed for job {job_id!r}: {exc}") from exc
        if cur.rowcount != 1:
            raise ServiceError(f"job {job_id!r} is not in the journal")
        record = self.get(job_id)
        assert record is not None
        return record

    def start(self, job_id: str, stage: Stage = Stage.TO_PICK) -> JobRecord:
        """Mark a job ``active`` at ``stage`` (keeps a later stage of a resumed job)."""
        current = self.get(job_id)
        if current is not None and current.stage is not None:
            stage = current.stage
        return self._update(job_id, "status = 'active', stage = ?", (str(stage),))

    def advance(self, job_id: str, stage: Stage) -> JobRecord:
        """Record that an active job reached ``stage``."""
        return self._update(job_id, "stage = ?", (str(stage),))

    def finish(self, job_id: str) -> JobRecord:
        """Mark a job ``done``."""
        return self._update(job_id, "status = 'done', reason = NULL", ())

    def fail(self, job_id: str, reason: str) -> JobRecord:
        """Mark a job ``failed`` with the reason (e.g. ``estop``, a driver error)."""
        return self._update(job_id, "status = 'failed', reason = ?", (reason,))
