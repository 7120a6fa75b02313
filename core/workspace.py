"""A workspace: one folder holding a project's scans, cleaned scans, annotations, fits, the database in use and
estimation results, indexed by one SQLite file (sqlite3 from the standard library; no Qt).

Layout::

    W/
      workspace.sqlite     the index (schema below); PRAGMA application_id = 0x4F4D5457 ("OMTW")
      meshes/scans/<id>.ply, meshes/cleaned/<id>.ply, meshes/fits/<id>.ply
      estimates/<id>.npz   the estimated shapes of one estimation (posture -> (N, 3))

Every write is one transaction (``with workspace.transaction():`` groups several); a mesh file is written to a
temporary name and renamed into place before the row that points at it is committed, and removed again if the
transaction fails, so the index never points at a half-written file.

Saved state and autosave: ``save_state(state)`` stores the application's edited state (a JSON-able dict) as the
saved version; ``autosave(state)`` stores a snapshot beside it without touching the saved one. Opening a workspace
marks a session as running; ``close()`` marks it ended. If the previous session did not end (a crash) and its
autosave is newer than the saved state, ``recovery_state()`` returns that autosave so the app can restore it.

A file that is not SQLite, or SQLite written by something else, or a newer schema, raises WorkspaceError with a
message that says which.

A damaged index opens as far as it is intact: a row whose JSON is corrupt (or nested too deeply) or whose file path
leads outside the workspace folder is left out of the listings and reported by :meth:`Workspace.damaged`; a table
that was dropped is recreated empty on open (and reported); any other SQLite failure is a WorkspaceError. Stored
paths are resolved inside the workspace folder (:func:`core.safefile.resolve_inside`), so no row reads or removes a
file outside it.
"""

from __future__ import annotations

import json
import os
import sqlite3
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import OmoteError
from core.jsonfile import parse_json
from core.safefile import atomic_file, remove_stale_staging, resolve_inside

WORKSPACE_FILE = "workspace.sqlite"
APPLICATION_ID = 0x4F4D5457  # "OMTW"
SCHEMA_VERSION = 1
VERDICTS = ("unreviewed", "accepted", "rejected", "needs_work")

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE scans (
    id INTEGER PRIMARY KEY, name TEXT NOT NULL, subject TEXT, posture TEXT, source TEXT,
    mesh_file TEXT NOT NULL, n_vertices INTEGER NOT NULL, n_faces INTEGER NOT NULL,
    metadata TEXT NOT NULL DEFAULT '{}', created REAL NOT NULL
);
CREATE TABLE cleaned_scans (
    id INTEGER PRIMARY KEY, scan_id INTEGER NOT NULL REFERENCES scans(id) ON DELETE CASCADE,
    steps TEXT NOT NULL DEFAULT '[]', mesh_file TEXT NOT NULL, n_vertices INTEGER NOT NULL,
    created REAL NOT NULL
);
CREATE TABLE annotations (
    id INTEGER PRIMARY KEY, scan_id INTEGER NOT NULL REFERENCES scans(id) ON DELETE CASCADE,
    cleaned_id INTEGER REFERENCES cleaned_scans(id) ON DELETE CASCADE,
    content TEXT NOT NULL, updated REAL NOT NULL, UNIQUE (scan_id, cleaned_id)
);
CREATE TABLE fits (
    id INTEGER PRIMARY KEY, scan_id INTEGER NOT NULL REFERENCES scans(id) ON DELETE CASCADE,
    template TEXT NOT NULL, mesh_file TEXT NOT NULL, parameters TEXT NOT NULL DEFAULT '{}',
    qa_verdict TEXT NOT NULL DEFAULT 'unreviewed', qa_notes TEXT NOT NULL DEFAULT '', qa_metrics TEXT NOT NULL DEFAULT '{}',
    created REAL NOT NULL
);
CREATE TABLE database_in_use (
    id INTEGER PRIMARY KEY CHECK (id = 1), path TEXT NOT NULL, summary TEXT NOT NULL DEFAULT '{}', opened REAL NOT NULL
);
CREATE TABLE estimates (
    id INTEGER PRIMARY KEY, input TEXT NOT NULL, parameters TEXT NOT NULL, summary TEXT NOT NULL,
    shapes_file TEXT, created REAL NOT NULL
);
CREATE TABLE state (
    kind TEXT PRIMARY KEY CHECK (kind IN ('saved', 'autosave')), content TEXT NOT NULL, written REAL NOT NULL
);
CREATE TABLE sessions (id INTEGER PRIMARY KEY, pid INTEGER NOT NULL, started REAL NOT NULL, ended REAL);
"""


_TABLES = {statement.split()[2]: statement.strip() for statement in _SCHEMA.split(";") if statement.strip()}
"""Table name -> its CREATE TABLE statement."""


class WorkspaceError(OmoteError):
    """A workspace folder or its index file is missing, corrupt, foreign or of an unsupported version."""


@dataclass(frozen=True)
class Scan:
    id: int
    name: str
    subject: str | None
    posture: str | None
    source: str | None
    mesh_file: Path
    n_vertices: int
    n_faces: int
    metadata: dict


@dataclass(frozen=True)
class Fit:
    id: int
    scan_id: int
    template: str
    mesh_file: Path
    parameters: dict
    qa_verdict: str
    qa_notes: str
    qa_metrics: dict


@dataclass(frozen=True)
class EstimateRecord:
    id: int
    input: str
    parameters: dict
    summary: dict
    shapes_file: Path | None
    created: float


def is_workspace(folder: str | Path) -> bool:
    return (Path(folder) / WORKSPACE_FILE).is_file()


class Workspace:
    """An open workspace folder. Use :meth:`create` or :meth:`open`; close with :meth:`close` (or ``with``)."""

    def __init__(self, folder: Path, connection: sqlite3.Connection, previous_session_crashed: bool) -> None:
        self.folder = folder
        self._db = connection
        self.previous_session_crashed = previous_session_crashed
        self._depth = 0
        self._pending_files: list[Path] = []
        self._damaged: dict[tuple[str, int | str], str] = {}
        self._session = self._start_session()

    # -- opening -------------------------------------------------------------------------------------------------

    @classmethod
    def create(cls, folder: str | Path) -> "Workspace":
        """Make a new workspace in `folder` (created; it must not already hold files other than a workspace)."""
        folder = Path(folder)
        if folder.exists() and not folder.is_dir():
            raise WorkspaceError(f"{folder} exists and is not a folder")
        if is_workspace(folder):
            raise WorkspaceError(f"{folder} already holds a workspace; open it instead")
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / WORKSPACE_FILE
        connection = _connect(path)
        try:
            with connection:
                connection.executescript(_SCHEMA)
                connection.execute(f"PRAGMA application_id = {APPLICATION_ID}")
                connection.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
                connection.executemany("INSERT INTO meta (key, value) VALUES (?, ?)", [
                    ("format", "omote-workspace"), ("schema_version", str(SCHEMA_VERSION)), ("created", str(time.time())),
                ])
        except BaseException:
            connection.close()
            path.unlink(missing_ok=True)
            raise
        return cls(folder, connection, previous_session_crashed=False)

    @classmethod
    def open(cls, folder: str | Path) -> "Workspace":
        """Open an existing workspace folder (or its workspace.sqlite file)."""
        folder = Path(folder)
        if folder.name == WORKSPACE_FILE:
            folder = folder.parent
        path = folder / WORKSPACE_FILE
        if not folder.is_dir():
            raise WorkspaceError(f"{folder}: no such workspace folder")
        if not path.is_file():
            raise WorkspaceError(f"{folder}: not an Omote workspace (no {WORKSPACE_FILE})")
        with open(path, "rb") as stream:
            header = stream.read(100)
        if not header.startswith(b"SQLite format 3\x00"):
            raise WorkspaceError(f"{path}: not an Omote workspace (the file is not an SQLite database; "
                                 "it may be corrupt)")
        connection = _connect(path, wal=False)  # change nothing in a file until it is known to be ours
        try:
            try:
                application_id = connection.execute("PRAGMA application_id").fetchone()[0]
                if application_id != APPLICATION_ID:  # (read through SQLite: the header may still be in the WAL)
                    raise WorkspaceError(f"{path}: an SQLite file written by another program (application id "
                                         f"{application_id:#x}), not an Omote workspace")
                check = connection.execute("PRAGMA quick_check").fetchone()[0]
                version = connection.execute("PRAGMA user_version").fetchone()[0]
                fmt = connection.execute("SELECT value FROM meta WHERE key = 'format'").fetchone()
            except (sqlite3.DatabaseError, UnicodeDecodeError) as error:
                raise WorkspaceError(f"{path}: the workspace index is corrupt ({error})") from None
            if check != "ok":
                raise WorkspaceError(f"{path}: the workspace index is corrupt ({check})")
            if fmt is None or fmt[0] != "omote-workspace":
                raise WorkspaceError(f"{path}: not an Omote workspace (no format entry)")
            if version > SCHEMA_VERSION:
                raise WorkspaceError(f"{path}: workspace schema version {version} is newer than this Omote reads "
                                     f"({SCHEMA_VERSION}); update Omote")
            if version < 1:
                raise WorkspaceError(f"{path}: workspace schema version {version} is not supported")
            try:
                recreated = _recreate_missing_tables(connection)
                last = connection.execute("SELECT ended FROM sessions ORDER BY id DESC LIMIT 1").fetchone()
                connection.execute("PRAGMA journal_mode = WAL")
            except sqlite3.DatabaseError as error:
                raise WorkspaceError(f"{path}: the workspace index is damaged ({error})") from None
        except BaseException:
            connection.close()
            raise
        crashed = last is not None and last[0] is None
        workspace = cls(folder, connection, previous_session_crashed=crashed)
        for table in recreated:
            workspace._damaged[("table", table)] = (f"{path}: table {table!r} was missing; recreated empty (what it "
                                                    "held is lost)")
        return workspace

    @classmethod
    def open_or_create(cls, folder: str | Path) -> "Workspace":
        return cls.open(folder) if is_workspace(folder) else cls.create(folder)

    def _start_session(self) -> int:
        with self.transaction() as db:
            return int(db.execute("INSERT INTO sessions (pid, started) VALUES (?, ?)",
                                  (os.getpid(), time.time())).lastrowid)

    def close(self) -> None:
        """End the session cleanly (so the next open does not offer recovery) and close the index."""
        if self._db is None:
            return
        with self.transaction() as db:
            db.execute("UPDATE sessions SET ended = ? WHERE id = ?", (time.time(), self._session))
            db.execute("DELETE FROM sessions WHERE id NOT IN (SELECT id FROM sessions ORDER BY id DESC LIMIT 20)")
        self._db.close()
        self._db = None

    def abandon(self) -> None:
        """Close without ending the session, as a crash would (for tests of recovery)."""
        if self._db is not None:
            self._db.close()
            self._db = None

    def __enter__(self) -> "Workspace":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def path(self) -> Path:
        return self.folder / WORKSPACE_FILE

    @property
    def name(self) -> str:
        return self.folder.name

    # -- transactions ------------------------------------------------------------------------------------------

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """One atomic write (nested uses join the outer transaction). Files written inside are removed on failure."""
        if self._db is None:
            raise WorkspaceError(f"{self.folder}: the workspace is closed")
        outer = self._depth == 0
        if outer:
            self._db.execute("BEGIN IMMEDIATE")
            self._pending_files = []
        self._depth += 1
        try:
            yield self._db
        except BaseException as problem:
            self._depth -= 1
            if outer:
                self._db.execute("ROLLBACK")
                for file in self._pending_files:
                    file.unlink(missing_ok=True)
                self._pending_files = []
            if isinstance(problem, sqlite3.DatabaseError):
                raise WorkspaceError(f"{self.path}: the workspace index is damaged ({problem})") from None
            raise
        else:
            self._depth -= 1
            if outer:
                self._db.execute("COMMIT")
                self._pending_files = []

    def _store_mesh(self, kind: str, stem: str, mesh) -> str:
        """Write a Mesh under meshes/<kind>/ atomically; returns the path relative to the folder."""
        from core.io import write_mesh

        relative = Path("meshes") / kind / f"{stem}.ply"
        target = self.folder / relative
        target.parent.mkdir(parents=True, exist_ok=True)
        write_mesh(target, mesh)  # staged beside it and renamed into place; a killed write's staging goes next time
        self._pending_files.append(target)
        return relative.as_posix()

    def _next_id(self, table: str) -> int:
        return int(self._db.execute(f"SELECT COALESCE(MAX(id), 0) + 1 FROM {table}").fetchone()[0])

    def resolve(self, relative: str | None, what: str = "stored file") -> Path | None:
        """A stored path under the workspace folder (as ``folder / relative``, the folder as it was opened);
        WorkspaceError if it is absolute or leads out of the folder (by ``..`` or a symbolic link)."""
        if relative is None:
            return None
        resolve_inside(self.folder, relative, f"{self.path}: {what}", WorkspaceError)
        return self.folder / relative

    def _rows(self, query: str, parameters: tuple = ()) -> list[tuple]:
        """All rows of a read; a damaged index (a dropped table or column) is a WorkspaceError."""
        if self._db is None:
            raise WorkspaceError(f"{self.folder}: the workspace is closed")
        try:
            return self._db.execute(query, parameters).fetchall()
        except sqlite3.DatabaseError as error:
            raise WorkspaceError(f"{self.path}: the workspace index is damaged ({error})") from None

    def _json(self, text, what: str):
        if not isinstance(text, str):
            raise WorkspaceError(f"{self.path}: not a readable {what} (stored as {type(text).__name__}, not text)")
        return parse_json(text, f"{self.path}: ", what, WorkspaceError)

    def _intact(self, kind: str, row_id: int, build):
        """`build()`, or None with the reason recorded in :meth:`damaged` when the row is corrupt."""
        try:
            record = build()
        except WorkspaceError as error:
            self._damaged[(kind, row_id)] = f"{kind} {row_id}: {error}"
            return None
        self._damaged.pop((kind, row_id), None)
        return record

    def damaged(self) -> list[str]:
        """What could not be read, one line each: rows left out of the listings and tables recreated on open
        (rows are found by the listings: call :meth:`scans`, :meth:`fits` ... first, or :meth:`check`)."""
        return list(self._damaged.values())

    def check(self) -> list[str]:
        """Read every row once and return :meth:`damaged`."""
        for scan in self.scans():
            self.cleaned_scans(scan.id)
        self.fits()
        self.estimates()
        return self.damaged()

    # -- scans ---------------------------------------------------------------------------------------------------

    def add_scan(self, name: str, mesh, subject: str | None = None, posture: str | None = None,
                 source: str | None = None, metadata: dict | None = None) -> int:
        """Store a scan mesh (a core.mesh.Mesh) inside the workspace; returns its id."""
        with self.transaction() as db:
            scan_id = self._next_id("scans")
            relative = self._store_mesh("scans", str(scan_id), mesh)
            db.execute(
                "INSERT INTO scans (id, name, subject, posture, source, mesh_file, n_vertices, n_faces, metadata, "
                "created) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (scan_id, name, subject, posture, source, relative, mesh.n_vertices, len(mesh.faces),
                 _dump(metadata or {}), time.time()),
            )
        return scan_id

    def scans(self) -> list[Scan]:
        """The intact scans; a corrupt row is left out and reported by :meth:`damaged`."""
        rows = self._rows("SELECT id, name, subject, posture, source, mesh_file, n_vertices, n_faces, metadata "
                          "FROM scans ORDER BY id")
        records = (self._intact("scan", r[0], lambda r=r: Scan(
            r[0], r[1], r[2], r[3], r[4], self.resolve(r[5], "scan mesh file"), r[6], r[7],
            self._json(r[8], "scan metadata"))) for r in rows)
        return [record for record in records if record is not None]

    def scan(self, scan_id: int) -> Scan:
        for scan in self.scans():
            if scan.id == scan_id:
                return scan
        if ("scan", scan_id) in self._damaged:
            raise WorkspaceError(self._damaged[("scan", scan_id)])
        raise WorkspaceError(f"no scan {scan_id} in workspace {self.name}")

    def remove_scan(self, scan_id: int) -> None:
        """Remove a scan and everything derived from it (cleaned scans, annotations, fits) with their files.

        Only files inside the workspace folder are removed: a row naming a path outside it removes no file."""
        files = [r[0] for r in self._rows(
            "SELECT mesh_file FROM scans WHERE id = ? UNION ALL SELECT mesh_file FROM cleaned_scans WHERE scan_id = ? "
            "UNION ALL SELECT mesh_file FROM fits WHERE scan_id = ?", (scan_id, scan_id, scan_id))]
        with self.transaction() as db:
            if db.execute("DELETE FROM scans WHERE id = ?", (scan_id,)).rowcount == 0:
                raise WorkspaceError(f"no scan {scan_id} in workspace {self.name}")
        self._damaged.pop(("scan", scan_id), None)
        for relative in files:
            try:
                path = self.resolve(relative)
            except WorkspaceError:
                continue
            if path.is_file() or path.is_symlink():
                path.unlink(missing_ok=True)

    def add_cleaned_scan(self, scan_id: int, mesh, steps: list | None = None) -> int:
        with self.transaction() as db:
            self.scan(scan_id)
            cleaned_id = self._next_id("cleaned_scans")
            relative = self._store_mesh("cleaned", str(cleaned_id), mesh)
            db.execute("INSERT INTO cleaned_scans (id, scan_id, steps, mesh_file, n_vertices, created) "
                       "VALUES (?, ?, ?, ?, ?, ?)",
                       (cleaned_id, scan_id, _dump(steps or []), relative, mesh.n_vertices, time.time()))
        return cleaned_id

    def cleaned_scans(self, scan_id: int) -> list[tuple[int, Path, list]]:
        rows = self._rows("SELECT id, mesh_file, steps FROM cleaned_scans WHERE scan_id = ? ORDER BY id", (scan_id,))
        records = (self._intact("cleaned scan", r[0], lambda r=r: (
            r[0], self.resolve(r[1], "cleaned scan mesh file"), self._json(r[2], "cleaning steps"))) for r in rows)
        return [record for record in records if record is not None]

    # -- annotations -------------------------------------------------------------------------------------------

    def set_annotation(self, scan_id: int, content: dict, cleaned_id: int | None = None) -> None:
        """Store (replace) the annotation of a scan (or of one of its cleaned versions), as JSON."""
        with self.transaction() as db:
            self.scan(scan_id)
            db.execute("DELETE FROM annotations WHERE scan_id = ? AND cleaned_id IS ?", (scan_id, cleaned_id))
            db.execute("INSERT INTO annotations (scan_id, cleaned_id, content, updated) VALUES (?, ?, ?, ?)",
                       (scan_id, cleaned_id, _dump(content), time.time()))

    def annotation(self, scan_id: int, cleaned_id: int | None = None) -> dict | None:
        rows = self._rows("SELECT content FROM annotations WHERE scan_id = ? AND cleaned_id IS ?", (scan_id, cleaned_id))
        return None if not rows else self._json(rows[0][0], f"annotation of scan {scan_id}")

    # -- fits and their QA verdicts ----------------------------------------------------------------------------

    def add_fit(self, scan_id: int, mesh, template: str, parameters: dict | None = None,
                qa_metrics: dict | None = None) -> int:
        with self.transaction() as db:
            self.scan(scan_id)
            fit_id = self._next_id("fits")
            relative = self._store_mesh("fits", str(fit_id), mesh)
            db.execute("INSERT INTO fits (id, scan_id, template, mesh_file, parameters, qa_metrics, created) "
                       "VALUES (?, ?, ?, ?, ?, ?, ?)",
                       (fit_id, scan_id, template, relative, _dump(parameters or {}), _dump(qa_metrics or {}),
                        time.time()))
        return fit_id

    def set_fit_verdict(self, fit_id: int, verdict: str, notes: str = "") -> None:
        if verdict not in VERDICTS:
            raise WorkspaceError(f"unknown QA verdict {verdict!r}; use one of {', '.join(VERDICTS)}")
        with self.transaction() as db:
            if db.execute("UPDATE fits SET qa_verdict = ?, qa_notes = ? WHERE id = ?",
                          (verdict, notes, fit_id)).rowcount == 0:
                raise WorkspaceError(f"no fit {fit_id} in workspace {self.name}")

    def fits(self, scan_id: int | None = None) -> list[Fit]:
        query = "SELECT id, scan_id, template, mesh_file, parameters, qa_verdict, qa_notes, qa_metrics FROM fits"
        rows = self._rows(query + (" WHERE scan_id = ?" if scan_id is not None else "") + " ORDER BY id",
                          (() if scan_id is None else (scan_id,)))
        records = (self._intact("fit", r[0], lambda r=r: Fit(
            r[0], r[1], r[2], self.resolve(r[3], "fit mesh file"), self._json(r[4], "fit parameters"), r[5], r[6],
            self._json(r[7], "fit QA metrics"))) for r in rows)
        return [record for record in records if record is not None]

    # -- database in use ---------------------------------------------------------------------------------------

    def set_database(self, path: str | Path | None, summary: dict | None = None) -> None:
        with self.transaction() as db:
            db.execute("DELETE FROM database_in_use")
            if path is not None:
                db.execute("INSERT INTO database_in_use (id, path, summary, opened) VALUES (1, ?, ?, ?)",
                           (str(Path(path)), _dump(summary or {}), time.time()))

    def database_path(self) -> Path | None:
        rows = self._rows("SELECT path FROM database_in_use")
        return None if not rows else Path(rows[0][0])

    # -- estimation results ------------------------------------------------------------------------------------

    def add_estimate(self, input_label: str, parameters: dict, summary: dict,
                     shapes: dict[str, np.ndarray] | None = None) -> int:
        """Store one estimation: its parameters and summary (JSON) and optionally its shapes (an .npz file)."""
        with self.transaction() as db:
            estimate_id = self._next_id("estimates")
            relative = None
            if shapes:
                relative = f"estimates/{estimate_id}.npz"
                target = self.folder / relative
                remove_stale_staging(target.parent)
                with atomic_file(target) as staging, open(staging, "wb") as stream:
                    np.savez(stream, **{k: np.asarray(v, dtype=np.float64) for k, v in shapes.items()})
                self._pending_files.append(target)
            db.execute("INSERT INTO estimates (id, input, parameters, summary, shapes_file, created) "
                       "VALUES (?, ?, ?, ?, ?, ?)",
                       (estimate_id, input_label, _dump(parameters), _dump(summary), relative, time.time()))
        return estimate_id

    def estimates(self) -> list[EstimateRecord]:
        rows = self._rows("SELECT id, input, parameters, summary, shapes_file, created FROM estimates ORDER BY id")
        records = (self._intact("estimate", r[0], lambda r=r: EstimateRecord(
            r[0], r[1], self._json(r[2], "estimate parameters"), self._json(r[3], "estimate summary"),
            self.resolve(r[4], "estimate shapes file"), r[5])) for r in rows)
        return [record for record in records if record is not None]

    def estimate_shapes(self, estimate_id: int) -> dict[str, np.ndarray]:
        record = next((e for e in self.estimates() if e.id == estimate_id), None)
        if record is None and ("estimate", estimate_id) in self._damaged:
            raise WorkspaceError(self._damaged[("estimate", estimate_id)])
        if record is None:
            raise WorkspaceError(f"no estimate {estimate_id} in workspace {self.name}")
        if record.shapes_file is None:
            return {}
        from core.npzfile import read_npz

        return read_npz(record.shapes_file, "estimate shapes file", WorkspaceError)

    # -- application state, autosave, recovery -----------------------------------------------------------------

    def save_state(self, state: dict) -> None:
        """Store the saved state; the autosave is superseded (removed)."""
        with self.transaction() as db:
            db.execute("INSERT OR REPLACE INTO state (kind, content, written) VALUES ('saved', ?, ?)",
                       (_dump(state), time.time()))
            db.execute("DELETE FROM state WHERE kind = 'autosave'")

    def autosave(self, state: dict) -> None:
        with self.transaction() as db:
            db.execute("INSERT OR REPLACE INTO state (kind, content, written) VALUES ('autosave', ?, ?)",
                       (_dump(state), time.time()))

    def saved_state(self) -> dict | None:
        return self._state("saved")

    def autosaved_state(self) -> dict | None:
        return self._state("autosave")

    def _state(self, kind: str) -> dict | None:
        rows = self._rows("SELECT content FROM state WHERE kind = ?", (kind,))
        if not rows:
            return None
        return self._json(rows[0][0], f"stored {kind} state")

    def recovery_state(self) -> dict | None:
        """The autosave to restore after a crash: only when the last session did not end and it is newer."""
        if not self.previous_session_crashed:
            return None
        rows = dict(self._rows("SELECT kind, written FROM state"))
        if "autosave" not in rows or rows["autosave"] < rows.get("saved", float("-inf")):
            return None
        return self.autosaved_state()

    def discard_autosave(self) -> None:
        with self.transaction() as db:
            db.execute("DELETE FROM state WHERE kind = 'autosave'")


def _recreate_missing_tables(connection: sqlite3.Connection) -> list[str]:
    """Create the schema's tables that are missing (dropped); their names."""
    present = {r[0] for r in connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    missing = [name for name in _TABLES if name not in present]
    for name in missing:
        connection.execute(_TABLES[name])
    return missing


def _connect(path: Path, wal: bool = True) -> sqlite3.Connection:
    try:
        connection = sqlite3.connect(path, isolation_level=None, timeout=5.0, check_same_thread=False)
        connection.execute("PRAGMA foreign_keys = ON")
        if wal:
            connection.execute("PRAGMA journal_mode = WAL")
        connection.execute("PRAGMA synchronous = NORMAL")
    except (sqlite3.DatabaseError, UnicodeDecodeError) as error:
        raise WorkspaceError(f"{path}: cannot open the workspace index ({error})") from None
    return connection


def _dump(value) -> str:
    def default(item):
        if isinstance(item, np.generic):
            return item.item()
        if isinstance(item, np.ndarray):
            return item.tolist()
        if isinstance(item, Path):
            return str(item)
        raise TypeError(f"not JSON serialisable: {type(item).__name__}")

    return json.dumps(value, default=default)
