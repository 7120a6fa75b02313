"""Reviewing a template fit, without Qt: the residuals of the scan, the shape prior a fit is asked to use, the
summary of a finished fit, the subject and posture named by a scan's file, and adding approved fits to a database.

    scan_residuals(scan, result)           each scan vertex's distance to the fitted surface (mm), by the report's rules
    residuals_in_template_frame(...)       the same for a stored fit (its vertices and scan_to_template transform)
    PriorRequest / resolve_prior_job       "none" | "demo" | "database": the ShapePrior it means (in a worker)
    prior_choices / default_prior_choice   which priors are available for a template and an open database, and why
    FitReview                              a finished fit with its residuals; its summary sentences
    guess_subject_posture(name)            ("S012", "open_smile") from "S012_open_smile.ply"
    add_subject_job(folder, subject, ...)  append one subject's fits to a database folder (saved atomically)
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.database import POSTURES
from core.fit_quality import EXCLUSION_REASONS, MEASURED, scan_distances
from core.fitting import PRIOR_RESIDUAL_SHARE, FitOptions, FitResult
from core.mesh import Mesh, vertex_normals
from core.progress import Progress

RESIDUAL_LIMIT_MM = 10.0
PRIOR_LABELS = {"none": "none", "demo": "demo database", "database": "the open database"}
REASON_LABELS = {"outside_face_region": "outside the face region", "inside_opening": "inside an eye or the mouth",
                 "hole_boundary": "on a hole's rim", "facing_away": "facing away (behind the fit)",
                 "beyond_gate": f"beyond {RESIDUAL_LIMIT_MM:g} mm"}


@dataclass(frozen=True, eq=False)
class FitReview:
    """A finished fit and what the panel shows about it.

    scan : the scan that was fitted (its own frame and unit).  result : the core FitResult.
    residual_mm : (n_scan_vertices,) float, each scan vertex's distance to the fitted surface in mm; NaN where it is
        not measured (see :func:`scan_residuals`); excluded : the left-out vertices counted per reason.
    shown_residual_mm : the same on the vertices of the scan's display mesh (gui.views.scan_display: the mean over
        the vertices clustered into each vertex of a decimated copy; ``residual_mm`` itself for a small scan).
    prior_request : the :class:`PriorRequest` it was fitted with.  prior : the core.assist.ShapePrior that request
        resolved to in the worker and was offered to the fit (None: none chosen, or none available); the fit may
        still have set it aside (``result.report["shape_prior_note"]``).
    """

    scan: Mesh
    result: FitResult
    options: FitOptions
    residual_mm: np.ndarray
    seconds: float
    shown_residual_mm: np.ndarray | None = None
    prior_request: "PriorRequest | None" = None
    prior: object | None = None  # the core.assist.ShapePrior offered to the fit (None: none asked for or available)
    excluded: dict | None = None  # reason -> scan vertices left out of residual_mm (core.fit_quality)
    folds: np.ndarray | None = None  # (k,) template face ids of the fit's flipped face-region triangles

    @property
    def measured(self) -> np.ndarray:
        return self.residual_mm[np.isfinite(self.residual_mm)]

    def prior_parameters(self) -> dict:
        """The shape prior part of the stored parameters: what was chosen and which prior that meant."""
        request = self.prior_request or PriorRequest()
        return {"choice": request.choice, "database": request.database_name or None,
                "source": None if self.prior is None else self.prior.source}

    def summary(self, n_template_vertices: int) -> str:
        """The summary label: distances both ways over the populations the histogram shows, what was left out."""
        report, measured = self.result.report, self.measured
        used = int(np.isfinite(self.residual_mm).sum() + sum((self.excluded or {}).values()))
        left_out = ", ".join(f"{count:,} {REASON_LABELS[name]}" for name, count in (self.excluded or {}).items()
                             if count)
        scan_to_fit = (f"scan to fit: mean {measured.mean():.3f} mm, p95 {np.percentile(measured, 95):.3f} mm over "
                       f"{len(measured):,} scan vertices on the skin the fit covers (of {used:,}"
                       + (f"; left out: {left_out}" if left_out else "") + ")") if len(measured) else \
            "scan to fit: no scan vertex lies on the skin the fit covers"
        back = report.get("fit_to_scan_mean_mm")
        fit_to_scan = (f"fit to scan: mean {back:.3f} mm, p95 {report['fit_to_scan_p95_mm']:.3f} mm over "
                       f"{report['fit_to_scan_vertices']:,} face vertices with scan data; ") \
            if back is not None and np.isfinite(back) else ""
        closed = report.get("closed_openings") or []
        return (f"{scan_to_fit}; {fit_to_scan}{report['vertices_on_scan']:,} of {n_template_vertices:,} template "
                f"vertices on the scan; " + (f"closed: {', '.join(n.replace('_', ' ') for n in closed)}; "
                                             if closed else "")
                + f"unit {self.result.unit}, size ×{self.result.relative_size:.3f}; {self.seconds:.1f} s. "
                + self.prior_summary() + set_aside_summary(report, " "))

    def prior_summary(self) -> str:
        """One sentence for the summary label: the prior the fit used, or why it used none (the fit's note)."""
        request = self.prior_request or PriorRequest()
        report = self.result.report
        if request.choice == "none":
            return "No shape prior."
        label = PRIOR_LABELS[request.choice] + (f" {request.database_name}" if request.database_name else "")
        if self.prior is None:
            return f"No shape prior: {label} has none in the topology of template {self.result.template.name!r}."
        label += f" ({self.prior.model.n_samples:,} shapes, {self.prior.model.n_components} components)"
        if report.get("shape_prior_note"):
            return f"Shape prior {label} set aside — {report['shape_prior_note']}."
        residual = report.get("shape_prior_residual_mm")
        if report.get("shape_prior") is None or residual is None:
            return f"Shape prior {label} not used by the fit."
        return (f"Shape prior: {label}; its model fit lies {residual:.2f} mm (RMS over the closest "
                f"{PRIOR_RESIDUAL_SHARE:.0%}) from the annotation.")


def set_aside_summary(report: dict, prefix: str = "") -> str:
    """`prefix` and a sentence naming the annotated lines the fit set aside and why (``lines_set_aside``: a detected
    face outline that folded the face), or "" when it set none aside."""
    aside = report.get("lines_set_aside") or {}
    if not aside:
        return ""
    return prefix + " ".join(f"Line {name.replace('_', ' ')} set aside: {why}." for name, why in aside.items())


def scan_residuals(scan: Mesh, result: FitResult, limit_mm: float = RESIDUAL_LIMIT_MM) -> tuple[np.ndarray, dict]:
    """((n,) float mm, left-out counts): every scan vertex's distance to the fit's surface, measured by the rules of
    the fit report (core.fit_quality.scan_distances: the skin the fit covers, nearer than `limit_mm`); NaN for
    vertices no face uses and for those left out, counted per reason (core.fit_quality.EXCLUSION_REASONS)."""
    return residuals_in_template_frame(scan, result.template, result.vertices, result.scan_to_template, limit_mm)


def residuals_in_template_frame(scan: Mesh, template, vertices: np.ndarray, scan_to_template: np.ndarray,
                                limit_mm: float = RESIDUAL_LIMIT_MM) -> tuple[np.ndarray, dict]:
    """:func:`scan_residuals` of a stored fit: `vertices` (N, 3) in the template's frame and topology, and the
    (4, 4) `scan_to_template` transform of its report (a batch item's fit.ply and report.json)."""
    used = np.zeros(scan.n_vertices, dtype=bool)
    used[np.asarray(scan.faces).ravel()] = True
    transform = np.asarray(scan_to_template, dtype=np.float64)
    points = np.asarray(scan.vertices, dtype=np.float64)[used] @ transform[:3, :3].T + transform[:3, 3]
    normals = vertex_normals(np.asarray(scan.vertices, dtype=np.float64), scan.faces)[used] @ transform[:3, :3].T
    distances, reasons = scan_distances(template, np.asarray(vertices, dtype=np.float64), points, limit_mm, normals)
    residual = np.full(scan.n_vertices, np.nan)
    residual[np.flatnonzero(used)[reasons == MEASURED]] = distances[reasons == MEASURED]
    excluded = {name: int((reasons == k + 1).sum()) for k, name in enumerate(EXCLUSION_REASONS)}
    return residual, excluded


@dataclass(frozen=True, eq=False)
class PriorRequest:
    """The shape prior a fit is asked to use (made on the UI thread: references only, nothing computed).

    choice : "none", "demo" (the demo database's prior: fit_job's ``model="auto"``) or "database" (the open one).
    database : the open FaceDatabase, for "database".  database_name : its folder, or "(in memory)".
    demo_folder : True when the open database is the cached demo database itself (its prior is cached on disk).
    prior : a ShapePrior already built from `database` (the panel keeps the last one), or None.
    """

    choice: str = "none"
    database: object | None = None
    database_name: str = ""
    demo_folder: bool = False
    prior: object | None = None


def resolve_prior_job(request: PriorRequest, template):
    """Worker job: the ShapePrior `request` means, or None, resolved by :func:`core.assist.resolve_shape_prior_job`
    ("demo" and the open demo database: its "auto"; building one from a database takes seconds)."""
    from core.assist import resolve_shape_prior_job
    from core.fitting import FittingError

    if request.choice == "none":
        return None
    if request.choice == "demo" or request.demo_folder:
        model = "auto"
    elif request.choice != "database" or request.database is None:
        raise FittingError(f"unknown shape prior choice {request.choice!r}")
    elif request.prior is not None:
        return request.prior
    else:
        model = request.database
    prior, _ = yield from resolve_shape_prior_job(model, template, FittingError, name=request.database_name)
    return prior


def demo_database_folder() -> Path:
    """Where the demo database is cached (core.synth.generate.default_database_path)."""
    from core.synth.generate import default_database_path

    return default_database_path()


def database_identity(database, path) -> tuple[str, bool]:
    """(name, is the cached demo database) of an open database: its folder's name ("(in memory)" without a path)
    and whether that folder is the demo database's (whose prior is cached on disk)."""
    if path is None:
        return "(in memory)", False
    try:
        demo = Path(path).resolve() == demo_database_folder().resolve()
    except OSError:
        demo = False
    return Path(path).name, demo


def prior_choices(template, database=None, database_path=None) -> dict[str, tuple[bool, str]]:
    """choice ("none", "demo", "database") -> (available, why / what it is) for fitting `template` with the open
    `database` (None: none open) read from `database_path`."""
    demo_folder = demo_database_folder()
    choices = {"none": (True, "Fit without a statistical shape prior (stage 1: the similarity-placed template)")}
    if template.name != "default":
        choices["demo"] = (False, f"The demo database's prior is in the default template's topology; this fit "
                                  f"uses template {template.name!r}")
    elif not (demo_folder / "database.json").is_file():
        choices["demo"] = (False, "The demo database is not in the cache yet: File > Open Demo Database "
                                  "generates it once")
    else:
        choices["demo"] = (True, "The demo database's PCA prior (built once, about 20 s, then cached): the fit "
                                 "starts from the model fit to the annotation, and sets it aside with a note "
                                 "when it cannot reach the face")
    if database is None:
        choices["database"] = (False, "No database is open (File > Open Database…, the Database panel)")
        return choices
    name, _ = database_identity(database, database_path)
    if database.n_vertices != template.n_vertices or not np.array_equal(database.faces, template.faces):
        choices["database"] = (False, f"The open database {name} ({database.n_vertices:,} vertices) is not in "
                                      f"the topology of the fit template {template.name!r} "
                                      f"({template.n_vertices:,} vertices)")
    else:
        choices["database"] = (True, f"A PCA prior of the open database {name} ({database.n_shapes:,} shapes of "
                                     f"{len(database.subject_ids):,} subjects), built in the worker at the first "
                                     f"fit (seconds), then kept while the database is open")
    return choices


def default_prior_choice(choices: dict[str, tuple[bool, str]]) -> str:
    """The demo database when it is available, else none (never the open database: it may hold the subject
    being fitted, and is the user's to choose)."""
    return "demo" if choices["demo"][0] else "none"


def guess_subject_posture(name: str) -> tuple[str, str]:
    """("S012", "open_smile") from "S012_open_smile.ply"; the stem and "neutral" when no posture is named."""
    stem = Path(name).name.split(".")[0] if name else ""
    lowered = stem.lower()
    for posture in sorted(POSTURES, key=len, reverse=True):
        match = re.match(rf"^(?P<subject>.+?)[ _\-.]+{re.escape(posture)}$", lowered)
        if match:
            return stem[: len(match["subject"])], posture
    return stem or "subject", "neutral"


def add_subject_job(database_folder: Path, subject: str, fit_files: dict[str, Path], metadata: dict, template):
    """Worker job: read the fits (template frame, mm), append them as one subject, save; returns the folder."""
    from core.database import FaceDatabase, add_subject
    from core.io import read_mesh

    yield Progress(0.05, f"reading {len(fit_files)} fits")
    shapes = {posture: read_mesh(path, weld=False).vertices for posture, path in fit_files.items()}
    folder = Path(database_folder)
    if (folder / "database.json").is_file():
        yield Progress(0.3, f"opening {folder.name}")
        database = FaceDatabase.load(folder, mmap=False)
    else:  # a new database in the fits' template
        database = FaceDatabase(template, np.zeros((0, template.n_vertices, 3), np.float32), (), (), {},
                                {"source": "Omote Fit panel"})
    yield Progress(0.5, f"adding {subject}")
    database = add_subject(database, subject, shapes, metadata)
    yield Progress(0.7, f"saving {folder.name}")
    database.save(folder)
    yield Progress(1.0, f"added {subject} to {folder.name}")
    return folder


