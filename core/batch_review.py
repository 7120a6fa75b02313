"""The review queue of a batch folder (``omote batch --out DIR``), without Qt: its items, and review decisions.

    BatchFolder.open(DIR)          a batch folder (DIR/batch.sqlite with its ``items`` table); BatchReviewError if not
    folder.items()                 every item with its state, QA verdict and review (:class:`ReviewItem`)
    folder.set_review(s, p, r)     record (or, with None, clear) the review of one item, in one transaction
    folder.item_folder(s, p)       DIR/items/<subject>/<posture>, refused when it would lie outside DIR/items
    load_item_job(folder, item)    the item's report, cleaned scan and fit (in the scan's frame) and its residuals
    filter_items(items, ...)       the items with a verdict and a review state

The decisions are stored in their own table ``reviews`` of ``DIR/batch.sqlite`` (subject, posture, decision, note,
reviewed: the time as seconds since the epoch); ``omote batch`` owns the ``items`` table and never touches it. Every
write is one SQLite transaction, so a review is stored whole or not at all, whoever else has the table open.
A review names its item by subject and posture; both must be safe names (:func:`core.database.check_name`) and the
item's folder must resolve inside ``DIR/items``: a row naming ``..`` or an absolute path, or a symbolic link leading
out of the batch folder, is refused.
"""

from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import OmoteError
from core.progress import Progress

TABLE_FILE = "batch.sqlite"
DECISIONS = ("approved", "rejected")
REVIEW_STATES = ("unreviewed",) + DECISIONS
VERDICTS = ("pass", "check", "fail")
_ITEM_COLUMNS = ("subject", "posture", "state", "verdict", "distance_mean_mm", "flipped_triangles", "seconds", "error")


class BatchReviewError(OmoteError):
    """A folder that is not a batch, an item it does not hold, or a path leading out of the batch folder."""


@dataclass(frozen=True)
class Review:
    """One review decision: "approved" or "rejected", the reviewer's note, when (seconds since the epoch)."""

    decision: str
    note: str = ""
    reviewed: float = 0.0

    def __post_init__(self) -> None:
        if self.decision not in DECISIONS:
            raise BatchReviewError(f"a review decision is one of {', '.join(DECISIONS)}, got {self.decision!r}")
        if not isinstance(self.note, str):
            raise BatchReviewError(f"a review note is text, got {type(self.note).__name__}")


@dataclass(frozen=True)
class ReviewItem:
    """One row of the batch's ``items`` table with its review (None: not reviewed yet).

    state : "done" or "failed".  verdict : the fit's QA verdict (pass / check / fail; None when it failed or was
    not fitted).  error : the failed item's one-line error.
    """

    subject: str
    posture: str
    state: str
    verdict: str | None
    distance_mean_mm: float | None
    flipped_triangles: int | None
    seconds: float | None
    error: str | None
    review: Review | None = None

    @property
    def key(self) -> str:
        return f"{self.subject}/{self.posture}"

    @property
    def review_state(self) -> str:
        """"unreviewed", "approved" or "rejected"."""
        return "unreviewed" if self.review is None else self.review.decision


@dataclass(frozen=True, eq=False)
class ItemContent:
    """What the review queue shows of one item (from its folder).

    report : report.json (the fit's report with its ``qa``: verdict, reasons, thresholds), {} when there is none.
    scan : the cleaned scan (core.mesh.Mesh, mm), None when the batch ran without the clean step.
    fit_vertices : (N, 3) float, the fit in the scan's frame (mm); None without a fit.  faces : (M, 3) its triangles.
    residual_mm : (n_scan_vertices,) float, each scan vertex's distance to the fit (NaN where not measured, by
        the fit report's rules: core.fit_quality.scan_distances); None without a scan or a fit.
    template_to_scan : (4, 4) float, the fit's transform from the template's frame to the scan's.
    """

    item: ReviewItem
    report: dict
    scan: object | None
    fit_vertices: np.ndarray | None
    faces: np.ndarray | None
    residual_mm: np.ndarray | None
    template_to_scan: np.ndarray | None

    @property
    def qa(self) -> dict | None:
        return self.report.get("qa") or None


class BatchFolder:
    """An open batch folder. Each call opens the table for its own transaction (nothing is held open)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    @classmethod
    def open(cls, path: str | Path) -> BatchFolder:
        """The batch folder `path`; BatchReviewError when it is not a folder written by ``omote batch``."""
        path = Path(path)
        if not path.is_dir():
            raise BatchReviewError(f"{path}: not a folder (open the folder `omote batch --out` wrote)")
        table = path / TABLE_FILE
        if not table.is_file():
            raise BatchReviewError(f"{path}: not a batch folder (it has no {TABLE_FILE}; `omote batch --out` "
                                   f"writes one)")
        folder = cls(path.resolve())
        try:
            with folder._connect() as connection:
                names = {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        except sqlite3.DatabaseError as error:
            raise BatchReviewError(f"{table}: not a batch table ({error})") from None
        if "items" not in names:
            raise BatchReviewError(f"{table}: not a batch table (no items table)")
        return folder

    def _connect(self) -> sqlite3.Connection:
        """A connection to the existing table (never creates the file), waiting up to 10 s for another writer."""
        uri = (self.path / TABLE_FILE).as_uri() + "?mode=rw"
        try:
            connection = sqlite3.connect(uri, uri=True, timeout=10.0)
        except sqlite3.OperationalError as error:
            raise BatchReviewError(f"{self.path / TABLE_FILE}: cannot open ({error})") from None
        connection.execute("CREATE TABLE IF NOT EXISTS reviews (subject TEXT NOT NULL, posture TEXT NOT NULL, "
                           "decision TEXT NOT NULL, note TEXT NOT NULL, reviewed REAL NOT NULL, "
                           "PRIMARY KEY (subject, posture))")
        return connection

    def items(self) -> list[ReviewItem]:
        """Every item of the batch, ordered by subject and posture, with its review. A row whose subject or
        posture is not a safe name is refused (BatchReviewError)."""
        connection = self._connect()
        try:
            rows = connection.execute(f"SELECT {', '.join('i.' + c for c in _ITEM_COLUMNS)}, r.decision, r.note, "
                                      "r.reviewed FROM items i LEFT JOIN reviews r ON i.subject = r.subject AND "
                                      "i.posture = r.posture ORDER BY i.subject, i.posture").fetchall()
        except sqlite3.DatabaseError as error:
            raise BatchReviewError(f"{self.path / TABLE_FILE}: cannot read the items ({error})") from None
        finally:
            connection.close()
        items = []
        for row in rows:
            values = dict(zip(_ITEM_COLUMNS, row))
            self._check_names(values["subject"], values["posture"])
            decision, note, reviewed = row[len(_ITEM_COLUMNS):]
            review = Review(decision, note or "", float(reviewed or 0.0)) if decision in DECISIONS else None
            items.append(ReviewItem(**values, review=review))
        return items

    def item(self, subject: str, posture: str) -> ReviewItem:
        for candidate in self.items():
            if (candidate.subject, candidate.posture) == (subject, posture):
                return candidate
        raise BatchReviewError(f"{self.path}: no item {subject}/{posture} in the batch")

    def review(self, subject: str, posture: str) -> Review | None:
        return self.item(subject, posture).review

    def set_review(self, subject: str, posture: str, review: Review | None) -> None:
        """Store `review` for one item (None: it is not reviewed), in one transaction. An item that failed has no
        fit to approve: only a rejection is recorded for it."""
        item = self.item(subject, posture)
        if review is not None and review.decision == "approved" and item.state != "done":
            raise BatchReviewError(f"{item.key} {item.state}: it has no fit to approve ({item.error or 'no error'})")
        connection = self._connect()
        try:
            with connection:  # one transaction: committed whole, or rolled back
                if review is None:
                    connection.execute("DELETE FROM reviews WHERE subject = ? AND posture = ?", (subject, posture))
                else:
                    connection.execute("INSERT OR REPLACE INTO reviews (subject, posture, decision, note, reviewed) "
                                       "VALUES (?, ?, ?, ?, ?)",
                                       (subject, posture, review.decision, review.note,
                                        review.reviewed or time.time()))
        except sqlite3.DatabaseError as error:
            raise BatchReviewError(f"{self.path / TABLE_FILE}: cannot store the review of {item.key} ({error})") \
                from None
        finally:
            connection.close()

    def _check_names(self, subject, posture) -> None:
        from core.database import check_name

        check_name(subject, f"{self.path / TABLE_FILE}: item subject", BatchReviewError)
        check_name(posture, f"{self.path / TABLE_FILE}: item posture", BatchReviewError)

    def item_folder(self, subject: str, posture: str) -> Path:
        """``DIR/items/<subject>/<posture>``; BatchReviewError for a name that is not safe or a folder that resolves
        outside ``DIR/items`` (a symbolic link)."""
        self._check_names(subject, posture)
        root = (self.path / "items").resolve()
        folder = (root / subject / posture).resolve()
        if not folder.is_relative_to(root):
            raise BatchReviewError(f"{self.path}: item {subject}/{posture} leads out of the batch folder ({folder})")
        return folder

    def item_file(self, item: ReviewItem, name: str) -> Path | None:
        """The file `name` of an item's folder when it is there (and resolves inside it), else None."""
        folder = self.item_folder(item.subject, item.posture)
        path = (folder / name).resolve()
        if not path.is_relative_to(folder):
            raise BatchReviewError(f"{self.path}: {item.key}/{name} leads out of the batch folder ({path})")
        return path if path.is_file() else None


def filter_items(items, verdict: str | None = None, review: str | None = None) -> list[ReviewItem]:
    """The items with QA `verdict` (pass / check / fail, or "failed" for the items that failed; None: any) and
    review state `review` (unreviewed / approved / rejected; None: any)."""
    if verdict is not None and verdict not in VERDICTS + ("failed",):
        raise BatchReviewError(f"verdict filter {verdict!r}: one of {', '.join(VERDICTS)}, failed")
    if review is not None and review not in REVIEW_STATES:
        raise BatchReviewError(f"review filter {review!r}: one of {', '.join(REVIEW_STATES)}")
    chosen = []
    for item in items:
        if verdict == "failed" and item.state != "failed":
            continue
        if verdict not in (None, "failed") and item.verdict != verdict:
            continue
        if review is not None and item.review_state != review:
            continue
        chosen.append(item)
    return chosen


def load_item_job(folder: BatchFolder, item: ReviewItem, template=None):
    """Generator: the :class:`ItemContent` of `item`, yielding progress (reading the files, measuring residuals).

    template : the core.template.Template the batch fitted (default: "default", the one ``omote batch`` uses).
    """
    from core.fit_review import residuals_in_template_frame
    from core.io import read_mesh

    yield Progress(0.0, f"reading {item.key}")
    report_path = folder.item_file(item, "report.json")
    report = {}
    if report_path is not None:
        try:
            report = json.loads(report_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise BatchReviewError(f"{report_path}: not a readable report ({error})") from None
        if not isinstance(report, dict):
            raise BatchReviewError(f"{report_path}: not a report (a JSON object)")
    scan_path, fit_path = folder.item_file(item, "cleaned.ply"), folder.item_file(item, "fit.ply")
    scan = read_mesh(scan_path) if scan_path is not None else None
    yield Progress(0.3, f"reading {item.key}: the fit")
    fit_vertices = faces = residual = to_scan = None
    if fit_path is not None:
        if template is None:
            from core.template import load_template

            template = load_template("default")
        fit = read_mesh(fit_path, weld=False)
        if fit.n_vertices != template.n_vertices:
            raise BatchReviewError(f"{fit_path}: {fit.n_vertices:,} vertices, not in the topology of template "
                                   f"{template.name!r} ({template.n_vertices:,})")
        scan_to_template = np.asarray(report.get("scan_to_template", np.eye(4)), dtype=np.float64)
        if scan_to_template.shape != (4, 4) or not np.all(np.isfinite(scan_to_template)):
            raise BatchReviewError(f"{report_path}: scan_to_template is not a 4x4 matrix")
        to_scan = np.linalg.inv(scan_to_template)
        fit_vertices = np.asarray(fit.vertices) @ to_scan[:3, :3].T + to_scan[:3, 3]
        faces = np.asarray(template.faces)
        if scan is not None:
            yield Progress(0.5, f"measuring {item.key}: scan to fit")
            residual, _ = residuals_in_template_frame(scan, template, np.asarray(fit.vertices), scan_to_template)
    yield Progress(1.0, f"{item.key} ready")
    return ItemContent(item, report, scan, fit_vertices, faces, residual, to_scan)
