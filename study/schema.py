"""SQLite schema of the study store, its version, and step-by-step migrations.

The schema version lives in ``PRAGMA user_version``. ``migrate(conn)`` brings any database
this software knows up to :data:`SCHEMA_VERSION`, one version step per transaction, and
refuses a database written by newer software.

Version history
---------------
0 (legacy, :data:`LEGACY_V0_SCHEMA`): trials had no ``failures`` and no ``extra`` column
  (only the outcome was kept, so overlapping failure flags were lost), sessions had no
  ``mode``, and there was no ``questionnaire_answers`` table. A version-0 file is recognised by
  ``user_version = 0`` *and* an existing ``trials`` table (an empty file is simply created at
  the current version).
1 (:data:`SCHEMA_V1`): the layout below. Migration 0 -> 1 rebuilds ``trials`` (to
  add the outcome CHECK constraint), back-fills ``failures`` from the outcome (a failure
  outcome becomes a one-element list, anything else ``[]``), sets ``extra`` to ``{}``, adds
  ``sessions.mode`` and creates ``questionnaire_answers``.
2 (current): trials recorded as they happen (the recorder node). ``trials`` gains
  ``trial_uid`` (unique, the stream's id of the trial; NULL for one-shot records) and
  ``status``: ``in_flight`` (begun, not finished), ``complete``, or ``incomplete`` (left in
  flight by a killed writer); the result columns ``outcome``, ``grasp_attempts`` and
  ``protective_stops`` are NULL exactly while a trial is not complete (:data:`TRIALS_V2`).
  ``sessions`` gains ``session_uid`` (unique, NULL allowed). Migration 1 -> 2 rebuilds
  ``trials`` (NOT NULL and CHECK constraints change); every existing trial is ``complete``.

A new database is created at version 1 and brought up by the same migrations as an old
one, so a fresh file and a migrated one cannot differ.

JSON columns (``config``, ``failures``, ``extra``, ``detail``) hold UTF-8 JSON text.
Timestamps are ISO 8601 UTC strings; ``events.t_s`` is seconds since the start of the trial.
"""

from __future__ import annotations

import sqlite3

from core.errors import InputError

# the simulator's outcome vocabulary: a pure module, no simulator comes with it
from core.outcomes import FAILURES, OUTCOMES  # noqa: F401  (study.store imports them from here)

SCHEMA_VERSION = 2


EVENT_KINDS = (
    "trial_start", "trial_end",
    "robot_motion_start", "robot_motion_stop",
    "human_motion_start", "human_motion_stop",
    "first_contact", "grasp_close", "grasp_open", "release",
    "success", "failure",
    "protective_stop", "estop", "note",
)

_OUTCOME_SQL = ", ".join(f"'{o}'" for o in OUTCOMES)

SCHEMA_V1 = f"""
CREATE TABLE participants (
    id          INTEGER PRIMARY KEY,
    code        TEXT NOT NULL UNIQUE,
    age         INTEGER,
    handedness  TEXT,
    notes       TEXT,
    extra       TEXT NOT NULL DEFAULT '{{}}',
    created_at  TEXT NOT NULL
);
CREATE TABLE sessions (
    id                INTEGER PRIMARY KEY,
    participant_id    INTEGER REFERENCES participants(id),
    policy            TEXT NOT NULL,
    checkpoint        TEXT,
    software_version  TEXT NOT NULL,
    seed              INTEGER,
    mode              TEXT,
    config            TEXT NOT NULL DEFAULT '{{}}',
    started_at        TEXT NOT NULL,
    ended_at          TEXT
);
CREATE TABLE trials (
    id                   INTEGER PRIMARY KEY,
    session_id           INTEGER NOT NULL REFERENCES sessions(id),
    participant_id       INTEGER REFERENCES participants(id),
    object               TEXT NOT NULL,
    setting              TEXT NOT NULL,
    repeat               INTEGER NOT NULL,
    seed                 INTEGER NOT NULL,
    outcome              TEXT NOT NULL CHECK (outcome IN ({_OUTCOME_SQL})),
    failures             TEXT NOT NULL DEFAULT '[]',
    time_to_handover_s   REAL,
    grasp_attempts       INTEGER NOT NULL,
    min_hand_distance_m  REAL,
    max_ee_speed_mps     REAL,
    protective_stops     INTEGER NOT NULL,
    sim_time_s           REAL,
    extra                TEXT NOT NULL DEFAULT '{{}}',
    recorded_at          TEXT NOT NULL
);
CREATE INDEX trials_session ON trials(session_id);
CREATE INDEX trials_participant ON trials(participant_id);
CREATE TABLE events (
    id        INTEGER PRIMARY KEY,
    trial_id  INTEGER NOT NULL REFERENCES trials(id) ON DELETE CASCADE,
    t_s       REAL NOT NULL,
    kind      TEXT NOT NULL,
    detail    TEXT NOT NULL DEFAULT '{{}}'
);
CREATE INDEX events_trial ON events(trial_id, t_s);
CREATE TABLE questionnaire_answers (
    id              INTEGER PRIMARY KEY,
    participant_id  INTEGER NOT NULL REFERENCES participants(id),
    session_id      INTEGER REFERENCES sessions(id),
    statement_id    TEXT NOT NULL,
    value           INTEGER NOT NULL,
    scale           INTEGER NOT NULL CHECK (scale >= 2),
    answered_at     TEXT NOT NULL,
    CHECK (value BETWEEN 1 AND scale)
);
CREATE INDEX answers_participant ON questionnaire_answers(participant_id, session_id);
"""

# The legacy layout (documentation of what migration 0 -> 1 reads).
LEGACY_V0_SCHEMA = """
CREATE TABLE participants (
    id INTEGER PRIMARY KEY, code TEXT NOT NULL UNIQUE, age INTEGER, handedness TEXT,
    notes TEXT, extra TEXT NOT NULL DEFAULT '{}', created_at TEXT NOT NULL);
CREATE TABLE sessions (
    id INTEGER PRIMARY KEY, participant_id INTEGER REFERENCES participants(id),
    policy TEXT NOT NULL, checkpoint TEXT, software_version TEXT NOT NULL, seed INTEGER,
    config TEXT NOT NULL DEFAULT '{}', started_at TEXT NOT NULL, ended_at TEXT);
CREATE TABLE trials (
    id INTEGER PRIMARY KEY, session_id INTEGER NOT NULL REFERENCES sessions(id),
    participant_id INTEGER REFERENCES participants(id), object TEXT NOT NULL,
    setting TEXT NOT NULL, repeat INTEGER NOT NULL, seed INTEGER NOT NULL, outcome TEXT NOT NULL,
    time_to_handover_s REAL, grasp_attempts INTEGER NOT NULL, min_hand_distance_m REAL,
    max_ee_speed_mps REAL, protective_stops INTEGER NOT NULL, sim_time_s REAL,
    recorded_at TEXT NOT NULL);
CREATE TABLE events (
    id INTEGER PRIMARY KEY, trial_id INTEGER NOT NULL REFERENCES trials(id) ON DELETE CASCADE,
    t_s REAL NOT NULL, kind TEXT NOT NULL, detail TEXT NOT NULL DEFAULT '{}');
"""

_FAILURE_SQL = ", ".join(f"'{f}'" for f in FAILURES)

_TRIALS_V1_DDL = SCHEMA_V1[SCHEMA_V1.index("CREATE TABLE trials"):SCHEMA_V1.index(");", SCHEMA_V1.index("CREATE TABLE trials")) + 2]
_ANSWERS_V1_DDL = SCHEMA_V1[SCHEMA_V1.index("CREATE TABLE questionnaire_answers"):]


TRIAL_STATUSES = ("in_flight", "complete", "incomplete")

# trials at version 2: the result columns are NULL exactly while the trial is not complete
TRIALS_V2 = f"""
CREATE TABLE trials (
    id                   INTEGER PRIMARY KEY,
    session_id           INTEGER NOT NULL REFERENCES sessions(id),
    participant_id       INTEGER REFERENCES participants(id),
    trial_uid            TEXT,
    status               TEXT NOT NULL DEFAULT 'complete'
                         CHECK (status IN ({", ".join(f"'{s}'" for s in TRIAL_STATUSES)})),
    object               TEXT NOT NULL,
    setting              TEXT NOT NULL,
    repeat               INTEGER NOT NULL,
    seed                 INTEGER NOT NULL,
    outcome              TEXT CHECK (outcome IN ({_OUTCOME_SQL})),
    failures             TEXT NOT NULL DEFAULT '[]',
    time_to_handover_s   REAL,
    grasp_attempts       INTEGER,
    min_hand_distance_m  REAL,
    max_ee_speed_mps     REAL,
    protective_stops     INTEGER,
    sim_time_s           REAL,
    extra                TEXT NOT NULL DEFAULT '{{}}',
    recorded_at          TEXT NOT NULL,
    CHECK ((status = 'complete') =
           (outcome IS NOT NULL AND grasp_attempts IS NOT NULL AND protective_stops IS NOT NULL))
)"""
_TRIAL_INDEXES_V1 = ("CREATE INDEX trials_session ON trials(session_id)",
                     "CREATE INDEX trials_participant ON trials(participant_id)")
_TRIAL_INDEXES_V2 = (*_TRIAL_INDEXES_V1, "CREATE UNIQUE INDEX trials_uid ON trials(trial_uid)")

# columns every trials layout since version 0 has, copied as they are by the rebuilds
_TRIAL_COLUMNS_V0 = ("id, session_id, participant_id, object, setting, repeat, seed, outcome, time_to_handover_s, "
                     "grasp_attempts, min_hand_distance_m, max_ee_speed_mps, protective_stops, sim_time_s, "
                     "recorded_at")


def _statements(script: str) -> list[str]:
    return [stmt for stmt in script.split(";") if stmt.strip()]


def _rebuild_trials(conn: sqlite3.Connection, ddl: str, indexes: tuple[str, ...], columns: str, select: str) -> None:
    """Replace ``trials`` by the layout ``ddl`` and its ``indexes`` (SQLite's documented
    table-rebuild procedure; foreign keys are off), copying ``columns`` from
    ``SELECT select FROM trials``."""
    conn.execute(ddl.replace("CREATE TABLE trials", "CREATE TABLE trials_new", 1))
    conn.execute(f"INSERT INTO trials_new ({columns}) SELECT {select} FROM trials")
    conn.execute("DROP TABLE trials")
    conn.execute("ALTER TABLE trials_new RENAME TO trials")
    for stmt in indexes:
        conn.execute(stmt)


def _migrate_0_to_1(conn: sqlite3.Connection) -> None:
    bad = _rows(conn, f"SELECT DISTINCT outcome FROM trials WHERE outcome NOT IN ({_OUTCOME_SQL})")
    if bad:
        raise MigrationError(f"version 0 -> 1: trials hold unknown outcomes {[b[0] for b in bad]}; "
                             f"expected one of {list(OUTCOMES)}")
    conn.execute("ALTER TABLE sessions ADD COLUMN mode TEXT")
    _rebuild_trials(conn, _TRIALS_V1_DDL, _TRIAL_INDEXES_V1, f"{_TRIAL_COLUMNS_V0}, failures, extra",
                    f"{_TRIAL_COLUMNS_V0}, CASE WHEN outcome IN ({_FAILURE_SQL}) THEN json_array(outcome) "
                    "ELSE '[]' END, '{}'")
    conn.execute("CREATE INDEX IF NOT EXISTS events_trial ON events(trial_id, t_s)")
    for stmt in _statements(_ANSWERS_V1_DDL):
        conn.execute(stmt)


def _migrate_1_to_2(conn: sqlite3.Connection) -> None:
    conn.execute("ALTER TABLE sessions ADD COLUMN session_uid TEXT")
    conn.execute("CREATE UNIQUE INDEX sessions_uid ON sessions(session_uid)")
    columns = f"{_TRIAL_COLUMNS_V0}, failures, extra"
    _rebuild_trials(conn, TRIALS_V2, _TRIAL_INDEXES_V2, f"{columns}, status", f"{columns}, 'complete'")


# MIGRATIONS[v] upgrades a database at version v to version v + 1.
MIGRATIONS = {0: _migrate_0_to_1, 1: _migrate_1_to_2}


class MigrationError(InputError, RuntimeError):
    """The database cannot be brought to the current schema version."""


def _rows(conn: sqlite3.Connection, sql: str) -> list[tuple]:
    """Plain tuples whatever the connection's row factory."""
    cur = conn.cursor()
    cur.row_factory = None
    return cur.execute(sql).fetchall()


def user_version(conn: sqlite3.Connection) -> int:
    return int(_rows(conn, "PRAGMA user_version")[0][0])


def _has_tables(conn: sqlite3.Connection) -> bool:
    return _rows(conn, "SELECT count(*) FROM sqlite_master WHERE type = 'table'")[0][0] > 0


def migrate(conn: sqlite3.Connection) -> int:
    """Create the schema in an empty database or upgrade an older one step by step.

    Each step runs in its own transaction (SQLite DDL is transactional), so a failed step
    leaves the database at the previous version. Returns the final version. Raises
    :class:`MigrationError` for a database newer than this software or an unknown layout.
    The connection must be in autocommit mode (``isolation_level=None``).
    """
    if conn.in_transaction:
        raise MigrationError("migrate() needs a connection with no open transaction")
    version = user_version(conn)
    if version > SCHEMA_VERSION:
        raise MigrationError(f"database schema version {version} is newer than this software "
                             f"(knows up to {SCHEMA_VERSION}); upgrade the software")
    if version == 0 and not _has_tables(conn):
        conn.execute("BEGIN IMMEDIATE")
        try:
            # another process (a recorder node, say) may have created it while this one waited
            # for the write lock: check again under the lock
            if not _has_tables(conn):
                for stmt in _statements(SCHEMA_V1):
                    conn.execute(stmt)
                conn.execute("PRAGMA user_version = 1")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        version = user_version(conn)
    if version == 0:
        names = {r[0] for r in _rows(conn, "SELECT name FROM sqlite_master WHERE type = 'table'")}
        if "trials" not in names:
            raise MigrationError(f"database has tables {sorted(names)} but no schema version and no "
                                 "'trials' table: not a study database")
    while version < SCHEMA_VERSION:
        step = MIGRATIONS[version]
        # table rebuilds need foreign keys off (SQLite's documented ALTER procedure); the pragma
        # is a no-op inside a transaction, so set it before BEGIN
        fk = _rows(conn, "PRAGMA foreign_keys")[0][0]
        conn.execute("PRAGMA foreign_keys = OFF")
        conn.execute("BEGIN IMMEDIATE")
        try:
            if user_version(conn) == version:  # else another process took this step meanwhile
                step(conn)
                problems = _rows(conn, "PRAGMA foreign_key_check")
                if problems:
                    raise MigrationError(f"version {version} -> {version + 1}: foreign key violations {problems[:5]}")
                conn.execute(f"PRAGMA user_version = {version + 1}")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        finally:
            conn.execute(f"PRAGMA foreign_keys = {'ON' if fk else 'OFF'}")
        version = user_version(conn)
    return version
