"""The face database: shapes of many subjects in the nine postures, in one template topology.

On disk a database is a folder::

    DB/
      database.json   format "omote-database", version 1: the posture and subject of every shape (in the order of
                      shapes.npy), per-subject metadata, the vertex count, provenance
      shapes.npy      (M, N, 3) float32, millimetres, template vertex order; opened memory-mapped
      template/       the template the shapes are in (template.json + template.ply), so a database is self-contained

Shapes are float32 millimetres. ``FaceDatabase.load`` memory-maps ``shapes.npy``, so opening 1683 shapes of 10k
vertices costs a JSON parse and a header read.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import DatabaseError, OmoteError
from core.template import Template

DATABASE_FORMAT = "omote-database"
DATABASE_VERSION = 1

POSTURES = ("neutral", "i", "o", "u", "wide_open", "clenched", "protrusion", "open_smile", "closed_smile")
POSTURE_LABELS = {
    "neutral": "neutral",
    "i": "vowel /i/",
    "o": "vowel /o/",
    "u": "vowel /u/",
    "wide_open": "mouth wide open",
    "clenched": "teeth clenched, lips apart",
    "protrusion": "lips protruded",
    "open_smile": "open-mouth smile",
    "closed_smile": "closed-mouth smile",
}
METADATA_FIELDS = ("sex", "group", "age", "notes")


def check_posture(name: str) -> str:
    if name not in POSTURES:
        raise DatabaseError(f"unknown posture {name!r}; postures are {', '.join(POSTURES)}")
    return name


@dataclass(frozen=True, eq=False)
class FaceDatabase:
    """M shapes of N vertices in one template's topology, each with its subject and posture.

    template : the topology (faces), feature lines, regions.
    shapes : (M, N, 3) float32, millimetres.
    subjects, postures : (M,) the subject id and posture name of each shape.
    metadata : subject id -> {"sex", "group", "age", "notes", ...}; every subject has an entry (maybe empty).
    provenance : free-form description of where the shapes came from (generator parameters, manifest path, ...).
    """

    template: Template
    shapes: np.ndarray
    subjects: tuple[str, ...]
    postures: tuple[str, ...]
    metadata: dict[str, dict] = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        shapes = self.shapes
        if not isinstance(shapes, np.memmap):
            shapes = np.asarray(shapes, dtype=np.float32)
        if shapes.dtype != np.float32:
            shapes = shapes.astype(np.float32)
        if shapes.ndim != 3 or shapes.shape[2] != 3:
            raise DatabaseError(f"shapes must be an (M, N, 3) array, got shape {shapes.shape}")
        if shapes.shape[1] != self.template.n_vertices:
            raise DatabaseError(
                f"shapes have {shapes.shape[1]} vertices but the template has {self.template.n_vertices}"
            )
        subjects = tuple(str(s) for s in self.subjects)
        postures = tuple(str(p) for p in self.postures)
        if len(subjects) != len(shapes) or len(postures) != len(shapes):
            raise DatabaseError(
                f"{len(shapes)} shapes but {len(subjects)} subject ids and {len(postures)} posture names"
            )
        for posture in postures:
            check_posture(posture)
        seen: set[tuple[str, str]] = set()
        for subject, posture in zip(subjects, postures):
            if (subject, posture) in seen:
                raise DatabaseError(f"subject {subject!r} has posture {posture!r} twice")
            seen.add((subject, posture))
        metadata = {s: dict(self.metadata.get(s, {})) for s in dict.fromkeys(subjects)}
        unknown = set(self.metadata) - set(metadata)
        if unknown:
            raise DatabaseError(f"metadata for subjects with no shapes: {', '.join(sorted(unknown)[:5])}")
        object.__setattr__(self, "shapes", shapes)
        object.__setattr__(self, "subjects", subjects)
        object.__setattr__(self, "postures", postures)
        object.__setattr__(self, "metadata", metadata)
        object.__setattr__(self, "_index", {key: i for i, key in enumerate(zip(subjects, postures))})

    # -- queries ---------------------------------------------------------------------------------------------------

    @property
    def n_shapes(self) -> int:
        return int(len(self.subjects))

    @property
    def n_vertices(self) -> int:
        return int(self.shapes.shape[1])

    @property
    def faces(self) -> np.ndarray:
        return self.template.faces

    @property
    def subject_ids(self) -> tuple[str, ...]:
        """Subjects in order of first appearance."""
        return tuple(dict.fromkeys(self.subjects))

    @property
    def posture_names(self) -> tuple[str, ...]:
        """The postures present in the database, in the canonical order."""
        present = set(self.postures)
        return tuple(p for p in POSTURES if p in present)

    def has(self, subject: str, posture: str) -> bool:
        return (subject, posture) in self._index

    def index(self, subject: str, posture: str) -> int:
        try:
            return self._index[(subject, posture)]
        except KeyError:
            if subject not in self.metadata:
                raise DatabaseError(f"no subject {subject!r} in the database") from None
            raise DatabaseError(f"subject {subject!r} has no {posture!r} shape") from None

    def shape(self, subject: str, posture: str = "neutral") -> np.ndarray:
        """(N, 3) float64 copy of one shape."""
        return np.array(self.shapes[self.index(subject, posture)], dtype=np.float64)

    def postures_of(self, subject: str) -> tuple[str, ...]:
        present = {p for s, p in zip(self.subjects, self.postures) if s == subject}
        return tuple(p for p in POSTURES if p in present)

    def select(
        self,
        subjects: Iterable[str] | None = None,
        postures: Iterable[str] | None = None,
        exclude_subjects: Iterable[str] = (),
        group: str | None = None,
    ) -> np.ndarray:
        """Indices of the shapes matching every given condition (all shapes when none is given)."""
        keep = np.ones(self.n_shapes, dtype=bool)
        if subjects is not None:
            wanted = set(subjects)
            keep &= np.array([s in wanted for s in self.subjects])
        if postures is not None:
            wanted_postures = {check_posture(p) for p in postures}
            keep &= np.array([p in wanted_postures for p in self.postures])
        excluded = set(exclude_subjects)
        if excluded:
            keep &= np.array([s not in excluded for s in self.subjects])
        if group is not None:
            keep &= np.array([self.metadata[s].get("group") == group for s in self.subjects])
        return np.flatnonzero(keep)

    def subset(self, indices: Sequence[int] | np.ndarray) -> "FaceDatabase":
        """A new in-memory database holding the given shapes."""
        indices = np.asarray(indices, dtype=np.int64)
        subjects = [self.subjects[i] for i in indices]
        return FaceDatabase(
            self.template,
            np.asarray(self.shapes[indices]),
            subjects,
            [self.postures[i] for i in indices],
            {s: self.metadata[s] for s in dict.fromkeys(subjects)},
            dict(self.provenance),
        )

    def summary(self) -> dict:
        """A JSON-able description (used by `omote db info`)."""
        counts = {p: int(sum(1 for q in self.postures if q == p)) for p in self.posture_names}
        groups: dict[str, int] = {}
        for meta in self.metadata.values():
            key = f"{meta.get('group', '?')}/{meta.get('sex', '?')}"
            groups[key] = groups.get(key, 0) + 1
        low = np.asarray(self.shapes.min(axis=(0, 1)), dtype=float)
        high = np.asarray(self.shapes.max(axis=(0, 1)), dtype=float)
        return {
            "shapes": self.n_shapes,
            "subjects": len(self.subject_ids),
            "vertices": self.n_vertices,
            "triangles": int(len(self.faces)),
            "template": self.template.name,
            "postures": counts,
            "complete_subjects": sum(1 for s in self.subject_ids if len(self.postures_of(s)) == len(self.posture_names)),
            "groups": dict(sorted(groups.items())),
            "bounds_mm": [low.round(2).tolist(), high.round(2).tolist()],
            "provenance": self.provenance,
        }

    # -- persistence -----------------------------------------------------------------------------------------------

    def save(self, folder: str | Path) -> Path:
        """Write the database folder atomically: into a sibling temporary folder, then renamed into place."""
        folder = Path(folder)
        if folder.exists() and not (folder / "database.json").is_file() and any(folder.iterdir()):
            raise DatabaseError(f"{folder} exists and is not an Omote database; refusing to overwrite it")
        folder.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
        try:
            np.save(staging / "shapes.npy", np.ascontiguousarray(self.shapes, dtype=np.float32))
            self.template.save(staging / "template")
            spec = {
                "format": DATABASE_FORMAT,
                "version": DATABASE_VERSION,
                "units": "mm",
                "n_shapes": self.n_shapes,
                "n_vertices": self.n_vertices,
                "postures_order": list(POSTURES),
                "shapes": [{"subject": s, "posture": p} for s, p in zip(self.subjects, self.postures)],
                "subjects": self.metadata,
                "provenance": self.provenance,
            }
            (staging / "database.json").write_text(json.dumps(spec, indent=1, default=_json_default))
            if folder.exists():
                retired = Path(tempfile.mkdtemp(prefix=f".{folder.name}.old.", dir=folder.parent))
                os.replace(folder, retired / folder.name)
                os.replace(staging, folder)
                shutil.rmtree(retired, ignore_errors=True)
            else:
                os.replace(staging, folder)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        return folder

    @classmethod
    def load(cls, folder: str | Path, mmap: bool = True) -> "FaceDatabase":
        """Open a database folder; `shapes` is memory-mapped read-only unless ``mmap=False``."""
        folder = Path(folder)
        spec_path = folder / "database.json"
        if not spec_path.is_file():
            raise DatabaseError(f"{folder}: not an Omote database (no database.json)")
        try:
            spec = json.loads(spec_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise DatabaseError(f"{spec_path}: unreadable ({error})") from None
        if not isinstance(spec, dict) or spec.get("format") != DATABASE_FORMAT:
            raise DatabaseError(f"{spec_path}: not an Omote database (format must be {DATABASE_FORMAT!r})")
        if spec.get("version") != DATABASE_VERSION:
            raise DatabaseError(
                f"{spec_path}: database version {spec.get('version')!r} is not supported (this Omote reads "
                f"version {DATABASE_VERSION})"
            )
        try:
            entries = spec["shapes"]
            subjects = [str(e["subject"]) for e in entries]
            postures = [str(e["posture"]) for e in entries]
            metadata = {str(k): dict(v) for k, v in spec.get("subjects", {}).items()}
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise DatabaseError(f"{spec_path}: malformed shape list ({error})") from None
        try:
            shapes = np.load(folder / "shapes.npy", mmap_mode="r" if mmap else None, allow_pickle=False)
        except (OSError, ValueError, EOFError) as error:
            raise DatabaseError(f"{folder / 'shapes.npy'}: unreadable ({error})") from None
        if shapes.ndim != 3 or shapes.shape[0] != len(entries) or shapes.shape[2] != 3:
            raise DatabaseError(
                f"{folder / 'shapes.npy'}: shape {shapes.shape} does not match the {len(entries)} shapes listed "
                "in database.json"
            )
        if shapes.dtype != np.float32:
            raise DatabaseError(f"{folder / 'shapes.npy'}: dtype {shapes.dtype}, expected float32")
        try:
            template = Template.load(folder / "template")
        except OmoteError as error:
            raise DatabaseError(f"{folder}: its template is unusable: {error}") from None
        return cls(template, shapes, subjects, postures, metadata, spec.get("provenance", {}))


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


# -- rigid alignment -------------------------------------------------------------------------------------------------


def rigid_transform(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation R and translation t with ``R @ source_i + t ~ target_i`` (Kabsch, no scaling).

    source, target : (k, 3) float. Returns R (3, 3), t (3,). The one implementation is
    :func:`core.alignment.similarity_transform` with ``allow_scale=False``.
    """
    from core.alignment import similarity_transform

    _, rotation, translation = similarity_transform(source, target, allow_scale=False)
    return rotation, translation


def align_subjects(database: FaceDatabase, reference: np.ndarray | None = None) -> FaceDatabase:
    """Remove each subject's head pose without aligning its expressions away.

    For every subject, the rigid transform that brings its neutral onto `reference` (default: the template's
    vertices) over the template's ``rigid`` region (all vertices when the template defines none) is computed once and
    applied to all of that subject's postures.
    """
    template = database.template
    region = template.regions.get("rigid", np.arange(template.n_vertices))
    reference = template.vertices if reference is None else np.asarray(reference, dtype=np.float64)
    shapes = np.array(database.shapes, dtype=np.float64)
    for subject in database.subject_ids:
        rows = database.select(subjects=[subject])
        neutral = database.index(subject, "neutral")
        rotation, translation = rigid_transform(shapes[neutral][region], reference[region])
        shapes[rows] = shapes[rows] @ rotation.T + translation
    return FaceDatabase(
        template, shapes.astype(np.float32), database.subjects, database.postures, database.metadata,
        {**database.provenance, "aligned": "rigid"},
    )


def add_subject(database: FaceDatabase, subject: str, shapes_by_posture: dict[str, np.ndarray],
                metadata: dict | None = None, reference: np.ndarray | None = None) -> FaceDatabase:
    """A new database: `database` plus one subject's shapes, head pose removed as :func:`align_subjects` does.

    Parameters
    ----------
    subject : the new subject's id (must not be in `database` yet).
    shapes_by_posture : posture name -> (N, 3) float, millimetres, template vertex order; must hold "neutral".
    metadata : {"sex", "group", "age", "notes", ...}; empty values are left out.
    reference : (N, 3) what the neutral is rigidly aligned onto over the ``rigid`` region (default: the template's
        vertices); the same rotation and translation are applied to every posture of the subject.

    Returns a new in-memory FaceDatabase (the inputs are not modified); save it with :meth:`FaceDatabase.save`.
    """
    subject = str(subject).strip()
    if not subject:
        raise DatabaseError("the subject id is empty")
    if subject in database.metadata:
        raise DatabaseError(f"subject {subject!r} is already in the database")
    if not shapes_by_posture:
        raise DatabaseError(f"no shapes given for subject {subject!r}")
    for posture in shapes_by_posture:
        check_posture(posture)
    if "neutral" not in shapes_by_posture:
        raise DatabaseError(f"subject {subject!r} needs a neutral shape (given: {', '.join(shapes_by_posture)})")
    template = database.template
    postures = [p for p in POSTURES if p in shapes_by_posture]
    shapes = []
    for posture in postures:
        shape = np.array(shapes_by_posture[posture], dtype=np.float64)
        if shape.shape != (template.n_vertices, 3):
            raise DatabaseError(f"the {posture} shape of {subject!r} has shape {shape.shape}; the database's "
                                f"template needs ({template.n_vertices}, 3)")
        if not np.isfinite(shape).all():
            raise DatabaseError(f"the {posture} shape of {subject!r} has non-finite coordinates")
        shapes.append(shape)
    shapes = np.stack(shapes)
    region = template.regions.get("rigid", np.arange(template.n_vertices))
    reference = template.vertices if reference is None else np.asarray(reference, dtype=np.float64)
    rotation, translation = rigid_transform(shapes[postures.index("neutral")][region], reference[region])
    shapes = shapes @ rotation.T + translation
    entry = {k: _metadata_value(k, v) for k, v in (metadata or {}).items() if v not in ("", None)}
    return FaceDatabase(
        template,
        np.concatenate([np.asarray(database.shapes, dtype=np.float32), shapes.astype(np.float32)]),
        [*database.subjects, *([subject] * len(postures))],
        [*database.postures, *postures],
        {**database.metadata, subject: entry},
        dict(database.provenance),
    )


# -- manifests -------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ManifestRow:
    line: int
    subject: str
    posture: str
    file: Path
    metadata: dict


def read_manifest(path: str | Path) -> list[ManifestRow]:
    """Parse a CSV manifest with columns ``subject,posture,file`` plus any metadata columns.

    `file` is relative to the manifest's folder. Row numbers are file line numbers (the header is line 1).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise DatabaseError(f"{path}: no such manifest") from None
    except (OSError, UnicodeDecodeError) as error:
        raise DatabaseError(f"{path}: unreadable manifest ({error})") from None
    reader = csv.DictReader(text.splitlines())
    columns = [c.strip() for c in (reader.fieldnames or [])]
    missing = [c for c in ("subject", "posture", "file") if c not in columns]
    if missing:
        raise DatabaseError(f"{path}: the manifest needs columns subject, posture, file; missing {', '.join(missing)}")
    rows = []
    for number, record in enumerate(reader, start=2):
        record = {(k or "").strip(): (v or "").strip() if isinstance(v, str) else v for k, v in record.items()}
        if not any(record.values()):
            continue
        if not all(isinstance(record.get(c), str) and record[c] for c in ("subject", "posture", "file")):
            raise DatabaseError(f"{path}:{number}: the row needs a subject, a posture and a file")
        meta = {k: _metadata_value(k, v) for k, v in record.items() if k not in ("subject", "posture", "file") and k}
        rows.append(ManifestRow(number, record["subject"], record["posture"], path.parent / record["file"], meta))
    if not rows:
        raise DatabaseError(f"{path}: the manifest lists no shapes")
    return rows


def _metadata_value(key: str, value):
    if key == "age" and value not in ("", None):
        try:
            age = float(value)
            return int(age) if age.is_integer() else age
        except ValueError:
            return value
    return value


def import_manifest(
    manifest: str | Path,
    align: str = "rigid",
    template: Template | None = None,
):
    """Build a database from a manifest; a generator yielding Progress, returning a FaceDatabase.

    Every mesh must have the same vertex count and triangles; the first row's mesh is the topology (or `template`'s
    when given, else the ``template/`` folder beside the manifest when there is one). Every bad row is collected and reported together in one DatabaseError, and nothing is returned.
    """
    from core.io import read_mesh
    from core.progress import Progress

    if align not in ("rigid", "none"):
        raise DatabaseError(f"--align must be 'rigid' or 'none', not {align!r}")
    rows = read_manifest(manifest)
    beside = Path(manifest).parent / "template"
    if template is None and (beside / "template.json").is_file():
        template = Template.load(beside)
    problems: list[str] = []
    seen: dict[tuple[str, str], int] = {}
    shapes: list[np.ndarray | None] = []
    faces = None if template is None else template.faces
    n_vertices = None if template is None else template.n_vertices
    first_vertices = None
    for k, row in enumerate(rows):
        yield Progress(0.9 * k / len(rows), f"reading {row.file.name}")
        shape = None
        if not row.subject:
            problems.append(f"row {row.line}: empty subject")
        if row.posture not in POSTURES:
            problems.append(f"row {row.line}: unknown posture {row.posture!r} (postures are {', '.join(POSTURES)})")
        key = (row.subject, row.posture)
        if key in seen:
            problems.append(f"row {row.line}: duplicate subject+posture {row.subject}/{row.posture} (first on row {seen[key]})")
        seen.setdefault(key, row.line)
        if not row.file.is_file():
            problems.append(f"row {row.line}: missing file {row.file}")
        else:
            try:
                mesh = read_mesh(row.file, weld=False)  # the template's vertex ids, seams or not
            except OmoteError as error:
                problems.append(f"row {row.line}: {error}")
            else:
                if faces is None:
                    faces, n_vertices, first_vertices = mesh.faces, mesh.n_vertices, mesh.vertices
                if mesh.n_vertices != n_vertices:
                    problems.append(f"row {row.line}: {row.file.name} has {mesh.n_vertices} vertices, expected {n_vertices}")
                elif not np.array_equal(mesh.faces, faces):
                    problems.append(f"row {row.line}: {row.file.name} has different triangles from the topology")
                else:
                    shape = mesh.vertices
        shapes.append(shape)
    subjects = {row.subject for row in rows}
    for subject in sorted(subjects):
        if (subject, "neutral") not in seen:
            problems.append(f"subject {subject!r} has no neutral shape")
    metadata: dict[str, dict] = {}
    for row in rows:
        entry = metadata.setdefault(row.subject, {})
        for key, value in row.metadata.items():
            if value in ("", None):
                continue
            if key in entry and entry[key] != value:
                problems.append(f"row {row.line}: subject {row.subject!r} has {key}={value!r}, earlier {entry[key]!r}")
            entry.setdefault(key, value)
    if problems:
        listing = "; ".join(problems[:20]) + (f"; and {len(problems) - 20} more" if len(problems) > 20 else "")
        raise DatabaseError(f"{manifest}: {len(problems)} bad row(s), nothing written: {listing}")
    if template is None:
        template = Template(name=f"{Path(manifest).stem}-topology", vertices=first_vertices, faces=faces,
                            description=f"topology of the first mesh in {Path(manifest).name}")
    database = FaceDatabase(
        template,
        np.stack(shapes).astype(np.float32),
        [row.subject for row in rows],
        [row.posture for row in rows],
        metadata,
        {"source": "manifest", "manifest": str(Path(manifest).name)},
    )
    if align == "rigid":
        yield Progress(0.95, "removing head pose")
        database = align_subjects(database)
    yield Progress(1.0, "done")
    return database


def export_database(database: FaceDatabase, folder: str | Path, mesh_format: str = "ply") -> Path:
    """Write every shape as a mesh plus ``manifest.csv`` so that `import_manifest` rebuilds the database.

    The template goes into ``template/`` beside the manifest; `import_manifest` picks it up from there.
    """
    from core.io import write_mesh
    from core.mesh import Mesh

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    database.template.save(folder / "template")
    present = {k for meta in database.metadata.values() for k in meta}
    keys = [k for k in METADATA_FIELDS if k in present] + sorted(present - set(METADATA_FIELDS))
    with open(folder / "manifest.csv", "w", newline="", encoding="utf-8") as stream:
        writer = csv.writer(stream)
        writer.writerow(["subject", "posture", "file", *keys])
        for i, (subject, posture) in enumerate(zip(database.subjects, database.postures)):
            name = f"{subject}_{posture}.{mesh_format}"
            write_mesh(folder / name, Mesh(np.asarray(database.shapes[i], dtype=np.float64), database.faces))
            meta = database.metadata[subject]
            writer.writerow([subject, posture, name, *[_csv_value(meta.get(k)) for k in keys]])
    return folder


def _csv_value(value) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    return str(value)
