"""The face database: shapes of many subjects in the nine postures, in one template topology.

On disk a database is a folder::

    DB/
      database.json   format "omote-database", version 1: the posture and subject of every shape (in the order of
                      shapes.npy), per-subject metadata, the vertex count, provenance
      shapes.npy      (M, N, 3) float32, millimetres, template vertex order; opened memory-mapped
      template/       the template the shapes are in (template.json + template.ply), so a database is self-contained

Shapes are float32 millimetres. ``FaceDatabase.load`` memory-maps ``shapes.npy``, so opening 1683 shapes of 10k
vertices costs a JSON parse and a header read.

Hostile folders and manifests: subject ids become file names (``db export``), so they are checked against a safe
character set (:func:`check_name`) wherever a database is made, opened or imported; ``shapes.npy`` must be a regular
file whose header declares exactly the float32 array its size holds; a database or export folder is written beside its
target and swapped into place (:func:`core.safefile.atomic_folder`), so a killed run leaves the old folder or nothing.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.errors import DatabaseError, OmoteError
from core.jsonfile import dumps, parse_json, read_json
from core.safefile import (TEXT_FILE_LIMIT, atomic_folder, check_regular_file, read_text, refuse_foreign_folder,
                           resolve_inside)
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
MANIFEST_COLUMNS = ("subject", "posture", "file")

SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
"""The characters of a subject id (and of any name that becomes part of a file name)."""
NAME_LIMIT = 128


def check_posture(name: str) -> str:
    if name not in POSTURES:
        raise DatabaseError(f"unknown posture {name!r}; postures are {', '.join(POSTURES)}")
    return name


def check_name(name, what: str = "subject id", error: type[Exception] = DatabaseError) -> str:
    """`name` if it is safe as part of a file name: letters, digits, ``.``, ``_`` and ``-``, starting with a letter or
    digit, no ``..``, at most :data:`NAME_LIMIT` characters; `error` otherwise."""
    if not isinstance(name, str) or len(name) > NAME_LIMIT or not SAFE_NAME.fullmatch(name) or ".." in name:
        shown = repr(name) if not isinstance(name, str) or len(name) <= 60 else repr(name[:60] + "...")
        raise error(f"{what} {shown} is not allowed: use letters, digits, '.', '_' and '-', starting with a letter "
                    f"or digit, without '..', at most {NAME_LIMIT} characters")
    return name


def group_label(meta: dict) -> str:
    """The group a subject is listed under (``<group>/<sex>``, ``?`` for a missing value): the one definition used
    by :meth:`FaceDatabase.summary` (``db info``) and matched by :meth:`FaceDatabase.select` (``db model --group``)."""
    return f"{meta.get('group', '?')}/{meta.get('sex', '?')}"


def in_group(meta: dict, group: str) -> bool:
    """Whether a subject's metadata is in `group`: its listed label (:func:`group_label`) or its ``group`` value."""
    return group == group_label(meta) or group == meta.get("group")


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
        for subject in dict.fromkeys(subjects):
            check_name(subject)
        seen: set[tuple[str, str]] = set()
        for subject, posture in zip(subjects, postures):
            if (subject, posture) in seen:
                raise DatabaseError(f"subject {subject!r} has posture {posture!r} twice")
            seen.add((subject, posture))
        for subject, meta in self.metadata.items():
            if not isinstance(meta, dict):
                raise DatabaseError(f"the metadata of subject {subject!r} must be a mapping, not "
                                    f"{type(meta).__name__}")
        metadata = {s: dict(self.metadata.get(s, {})) for s in dict.fromkeys(subjects)}
        unknown = set(self.metadata) - set(metadata)
        if unknown:
            raise DatabaseError(f"metadata for subjects with no shapes: {', '.join(sorted(unknown)[:5])}")
        object.__setattr__(self, "shapes", shapes)
        object.__setattr__(self, "subjects", subjects)
        object.__setattr__(self, "postures", postures)
        object.__setattr__(self, "metadata", metadata)
        object.__setattr__(self, "_index", {key: i for i, key in enumerate(zip(subjects, postures))})
        present: dict[str, set[str]] = {}
        for subject, posture in zip(subjects, postures):
            present.setdefault(subject, set()).add(posture)
        object.__setattr__(self, "_postures_of", {  # (a scan of all shapes per subject was 0.1 s per panel at start)
            subject: tuple(p for p in POSTURES if p in names) for subject, names in present.items()})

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
        """The subject's postures in the canonical order (none for an unknown subject)."""
        return self._postures_of.get(subject, ())

    def select(
        self,
        subjects: Iterable[str] | None = None,
        postures: Iterable[str] | None = None,
        exclude_subjects: Iterable[str] = (),
        group: str | None = None,
    ) -> np.ndarray:
        """Indices of the shapes matching every given condition (all shapes when none is given).

        group : a label as :meth:`summary` lists it (``asian/male``) or a ``group`` value (``asian``), see
            :func:`in_group`.
        """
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
            members = {s for s, meta in self.metadata.items() if in_group(meta, group)}
            keep &= np.array([s in members for s in self.subjects], dtype=bool)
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
            key = group_label(meta)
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
        """Write the database folder atomically (:func:`core.safefile.atomic_folder`): into a staging folder beside
        it, then swapped into place, so an existing database is replaced with no moment where nothing is at the path
        and a killed save leaves the old one; staging left by killed saves is removed."""
        folder = Path(folder)
        refuse_foreign_folder(folder, "database.json", "an Omote database", DatabaseError)
        with atomic_folder(folder) as staging:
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
            (staging / "database.json").write_text(dumps(spec, indent=1))  # strict JSON: NaN written as null
        return folder

    @classmethod
    def load(cls, folder: str | Path, mmap: bool = True) -> "FaceDatabase":
        """Open a database folder; `shapes` is memory-mapped read-only unless ``mmap=False``."""
        folder = Path(folder)
        spec_path = folder / "database.json"
        if not spec_path.exists():
            raise DatabaseError(f"{folder}: not an Omote database (no database.json)")
        spec = read_json(spec_path, "database file", DatabaseError)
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
            metadata = spec.get("subjects", {})
            if not isinstance(metadata, dict):
                raise TypeError(f"subjects must be a mapping, not {type(metadata).__name__}")
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise DatabaseError(f"{spec_path}: malformed shape list ({error})") from None
        for subject in dict.fromkeys(subjects):
            check_name(subject, f"{spec_path}: subject id")
        try:
            template = Template.load(folder / "template")
        except OmoteError as error:
            raise DatabaseError(f"{folder}: its template is unusable: {error}") from None
        shapes = _open_shapes(folder / "shapes.npy", (len(entries), template.n_vertices, 3), mmap)
        return cls(template, shapes, subjects, postures, metadata, spec.get("provenance", {}))


def _open_shapes(path: Path, expected: tuple[int, int, int], mmap: bool) -> np.ndarray:
    """The (M, N, 3) float32 array of ``shapes.npy``: a regular file whose header declares `expected` and whose size
    holds exactly that many values, checked before anything is loaded or mapped (a FIFO, a device or a header
    declaring 1e13 values is refused at once; :func:`core.npzfile.check_npy`)."""
    from core.npzfile import check_npy

    shape, _ = check_npy(path, "shapes file", DatabaseError, max_bytes=None, exact=True, dtype="<f4")
    if shape != expected:
        raise DatabaseError(f"{path}: shape {shape} does not match the {expected[0]} shapes of "
                            f"{expected[1]} vertices listed in database.json")
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError, EOFError) as error:
        raise DatabaseError(f"{path}: unreadable ({error})") from None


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
    shapes = np.array(database.shapes, dtype=np.float32)  # the one copy; aligned in place, a shape at a time
    _align_in_place(shapes, database.subjects, database.postures, database.template, reference)
    return FaceDatabase(
        database.template, shapes, database.subjects, database.postures, database.metadata,
        {**database.provenance, "aligned": "rigid"},
    )


def _align_in_place(shapes: np.ndarray, subjects: Sequence[str], postures: Sequence[str], template: Template,
                    reference: np.ndarray | None = None) -> None:
    """:func:`align_subjects` on a (M, N, 3) float32 array, in place; only one shape is float64 at a time."""
    region = template.regions.get("rigid", np.arange(template.n_vertices))
    reference = template.vertices if reference is None else np.asarray(reference, dtype=np.float64)
    rows_of: dict[str, list[int]] = {}
    neutral_of: dict[str, int] = {}
    for row, (subject, posture) in enumerate(zip(subjects, postures)):
        rows_of.setdefault(subject, []).append(row)
        if posture == "neutral":
            neutral_of[subject] = row
    for subject, rows in rows_of.items():
        if subject not in neutral_of:
            raise DatabaseError(f"subject {subject!r} has no 'neutral' shape")
        neutral = np.asarray(shapes[neutral_of[subject]], dtype=np.float64)
        rotation, translation = rigid_transform(neutral[region], reference[region])
        for row in rows:
            shapes[row] = np.asarray(shapes[row], dtype=np.float64) @ rotation.T + translation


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

    `file` is relative to the manifest's folder. Row numbers are file line numbers (the header is line 1; a row
    whose quoted cell holds a newline is numbered by its first line). Metadata cells are decoded as
    :func:`export_database` encodes them (:func:`_decode_cell`). A FIFO, a device, a file over
    :data:`core.safefile.TEXT_FILE_LIMIT`, a repeated column or an oversized cell is refused with one line.
    """
    path = Path(path)
    size = check_regular_file(path, "manifest", TEXT_FILE_LIMIT, DatabaseError)
    text = read_text(path, "manifest", size, DatabaseError)  # a buffer of the file's size, not of the limit
    reader = csv.reader(io.StringIO(text, newline=""))
    number = 1
    try:
        header = [_unescape(cell.strip()) for cell in next(reader, [])]
        repeated = sorted({c for c in header if c and header.count(c) > 1})
        if repeated:
            raise DatabaseError(f"{path}:1: the manifest names column(s) {', '.join(map(repr, repeated))} more than "
                                "once")
        missing = [c for c in MANIFEST_COLUMNS if c not in header]
        if missing:
            raise DatabaseError(f"{path}: the manifest needs columns subject, posture, file; missing "
                                f"{', '.join(missing)}")
        rows = []
        number = reader.line_num + 1
        for cells in reader:
            cells = [cell.strip() for cell in cells]
            extra = [cell for cell in cells[len(header):] if cell]
            if extra:
                raise DatabaseError(f"{path}:{number}: the row has {len(cells)} cells but the header names "
                                    f"{len(header)} columns")
            record = {name: cell for name, cell in zip(header, cells) if name}
            line, number = number, reader.line_num + 1
            if not any(record.values()):
                continue
            if not all(record.get(c) for c in MANIFEST_COLUMNS):
                raise DatabaseError(f"{path}:{line}: the row needs a subject, a posture and a file")
            meta = {k: _decode_cell(k, v) for k, v in record.items() if k not in MANIFEST_COLUMNS}
            rows.append(ManifestRow(line, record["subject"], record["posture"], path.parent / record["file"], meta))
    except csv.Error as error:
        raise DatabaseError(f"{path}:{number}: not a readable manifest ({error})") from None
    if not rows:
        raise DatabaseError(f"{path}: the manifest lists no shapes")
    return rows


_ESCAPE = "'"
_ESCAPED_STARTS = ("=", "+", "-", "@", "\t", "\r", _ESCAPE, "{", "[")
"""A text cell starting with one of these is written with a leading ``'``: formula characters (``=``, ``+``, ``-``,
``@``, tab, carriage return) so that a spreadsheet shows it as text, ``{`` and ``[`` so that it is not read back as a
JSON-encoded value, and ``'`` itself so that the escape round-trips."""


def _encode_cell(value) -> str:
    """A metadata value as a manifest cell: text escaped (:data:`_ESCAPED_STARTS`), mappings and lists as JSON,
    numbers as written, nothing for None and NaN. :func:`_decode_cell` reverses it."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, str):
        return _ESCAPE + value if value.startswith(_ESCAPED_STARTS) else value
    if isinstance(value, (dict, list, tuple)):
        return dumps(value, indent=None, separators=(",", ":"))
    return str(value)


def _unescape(text: str) -> str:
    return text[1:] if text.startswith(_ESCAPE) else text


def _decode_cell(key: str, text: str):
    """A manifest cell back as a metadata value (:func:`_encode_cell`): ``'`` + text is that text; a JSON object
    or array is decoded (kept as text when it is not valid JSON); ``age`` is a number when it reads as one."""
    if text.startswith(_ESCAPE):
        return _unescape(text)
    if text.startswith(("{", "[")):
        try:
            value = parse_json(text, "", "metadata cell", DatabaseError)
        except DatabaseError:
            return text
        return value if isinstance(value, (dict, list)) else text
    return _metadata_value(key, text)


def _metadata_value(key: str, value):
    if key == "age" and value not in ("", None):
        try:
            age = float(value)
            if not math.isfinite(age):
                return value
            return int(age) if age.is_integer() else age
        except (ValueError, OverflowError):
            return value
    return value


def import_manifest(
    manifest: str | Path,
    align: str = "rigid",
    template: Template | None = None,
):
    """Build a database from a manifest; a generator yielding Progress, returning a FaceDatabase.

    Every mesh must have the same vertex count and triangles; the first row's mesh is the topology (or `template`'s
    when given, else the ``template/`` folder beside the manifest when there is one). Every bad row is collected and
    reported together in one DatabaseError, and nothing is returned.

    The shapes are streamed into one preallocated (M, N, 3) float32 array, a mesh at a time, and aligned there in
    place: memory is about the size of the result, however many rows name the same mesh.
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
    shapes: np.ndarray | None = None
    faces = None if template is None else template.faces
    n_vertices = None if template is None else template.n_vertices
    first_vertices = None
    last_read: tuple[tuple, object] | None = None  # rows naming the same unchanged file read it once
    for k, row in enumerate(rows):
        yield Progress(0.9 * k / len(rows), f"reading {row.file.name}")
        try:
            check_name(row.subject, "subject id")
        except DatabaseError as error:
            problems.append(f"row {row.line}: {error}")
        if row.posture not in POSTURES:
            problems.append(f"row {row.line}: unknown posture {row.posture!r} (postures are {', '.join(POSTURES)})")
        key = (row.subject, row.posture)
        if key in seen:
            problems.append(f"row {row.line}: duplicate subject+posture {row.subject}/{row.posture} (first on row {seen[key]})")
        seen.setdefault(key, row.line)
        if not row.file.exists():
            problems.append(f"row {row.line}: missing file {row.file}")
            continue
        try:
            check_regular_file(row.file, "mesh file", None, DatabaseError)
            info = row.file.stat()
            identity = (str(row.file.resolve()), info.st_mtime_ns, info.st_size)
            if last_read is None or last_read[0] != identity:
                last_read = (identity, read_mesh(row.file, weld=False))  # the template's vertex ids, seams or not
            mesh = last_read[1]
        except OmoteError as error:
            problems.append(f"row {row.line}: {error}")
            continue
        if faces is None:
            faces, n_vertices, first_vertices = mesh.faces, mesh.n_vertices, mesh.vertices
        if mesh.n_vertices != n_vertices:
            problems.append(f"row {row.line}: {row.file.name} has {mesh.n_vertices} vertices, expected {n_vertices}")
        elif not np.array_equal(mesh.faces, faces):
            problems.append(f"row {row.line}: {row.file.name} has different triangles from the topology")
        else:
            if shapes is None:
                shapes = np.zeros((len(rows), n_vertices, 3), dtype=np.float32)
            shapes[k] = mesh.vertices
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
    subject_column = [row.subject for row in rows]
    posture_column = [row.posture for row in rows]
    provenance = {"source": "manifest", "manifest": str(Path(manifest).name)}
    if align == "rigid":
        yield Progress(0.95, "removing head pose")
        _align_in_place(shapes, subject_column, posture_column, template)
        provenance["aligned"] = "rigid"
    database = FaceDatabase(template, shapes, subject_column, posture_column, metadata, provenance)
    yield Progress(1.0, "done")
    return database


def export_database(database: FaceDatabase, folder: str | Path, mesh_format: str = "ply") -> Path:
    """Write every shape as a mesh plus ``manifest.csv`` so that `import_manifest` rebuilds the database.

    The template goes into ``template/`` beside the manifest; `import_manifest` picks it up from there. The folder
    is written atomically (:func:`core.safefile.atomic_folder`): a failed or killed export leaves the folder as it
    was (or nothing), never a part that re-imports as a smaller database. An existing `folder` is replaced only
    when it is empty or an earlier export (holds ``manifest.csv``). Every file written is checked to lie inside
    `folder`. Metadata cells are encoded by :func:`_encode_cell` (formula characters escaped, mappings and lists as
    JSON), so that the round trip keeps them as they were.
    """
    from core.io import write_mesh
    from core.mesh import Mesh

    folder = Path(folder)
    refuse_foreign_folder(folder, "manifest.csv", "an Omote export (no manifest.csv)", DatabaseError)
    present = {k for meta in database.metadata.values() for k in meta}
    clashing = sorted(present & set(MANIFEST_COLUMNS))
    if clashing:
        raise DatabaseError(f"metadata field(s) {', '.join(map(repr, clashing))} clash with the manifest's own "
                            "columns; rename them before exporting")
    keys = [k for k in METADATA_FIELDS if k in present] + sorted(present - set(METADATA_FIELDS))
    with atomic_folder(folder) as staging:
        database.template.save(staging / "template")
        with open(staging / "manifest.csv", "w", newline="", encoding="utf-8") as stream:
            writer = csv.writer(stream)
            writer.writerow(["subject", "posture", "file", *(_encode_cell(k) for k in keys)])
            for i, (subject, posture) in enumerate(zip(database.subjects, database.postures)):
                name = f"{check_name(subject)}_{check_posture(posture)}.{mesh_format}"
                target = resolve_inside(staging, name, "exported mesh", DatabaseError)
                write_mesh(target, Mesh(np.asarray(database.shapes[i], dtype=np.float64), database.faces))
                meta = database.metadata[subject]
                writer.writerow([subject, posture, name, *[_encode_cell(meta.get(k)) for k in keys]])
    return folder
