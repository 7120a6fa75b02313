"""Whole synthetic face databases: identities x nine postures on the default generic mesh.

Posture style. Each subject's posture amplitudes are gains (:class:`core.synth.postures.PostureStyle`)

    gain_k = exp(style_noise * (style_correlation * s_k + sqrt(1 - style_correlation**2) * e_k))

where s_k is a unit-variance combination of the subject's own measurements standardised over the whole population
(jaw opening with face and lower-face height, smile with mouth and face width, spreading with mouth width,
rounding and protrusion with lip thickness and lip protrusion, lip separation with upper-lip height) and e_k is an
idiosyncratic standard normal. ``style_correlation`` = 1: amplitudes fully determined by shape; 0: independent of
shape. ``style_noise`` is the log-SD of the gains (0.25 ~ +-25 %).

Sex/group mix: for 187 subjects the paper's database (69 male + 36 female Asian, 45 + 34 white, 2 + 1 black);
other sizes scale that mix proportionally (largest remainders, deterministic). Ages 18-60, skewed young.
"""

from __future__ import annotations

import filecmp
import logging
import os
import shutil
import tempfile
from collections.abc import Callable
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.database import FaceDatabase
from core.errors import OmoteError
from core.progress import Job, Progress, run, scaled
from core.synth import face
from core.synth.generic_mesh import GenericMesh, default_generic_mesh
from core.synth.postures import POSTURES, PostureStyle, check_posture, deform

log = logging.getLogger("omote.synth")

PAPER_MIX = ((("male", "asian"), 69), (("female", "asian"), 36), (("male", "white"), 45), (("female", "white"), 34),
             (("male", "black"), 2), (("female", "black"), 1))
DEFAULT_SUBJECTS = 187
DEFAULT_SEED = 0
DEFAULT_STYLE_CORRELATION = 0.7
DEFAULT_STYLE_NOISE = 0.25
DEFAULT_DATABASE = "default-v1"

_STYLE_TERMS = {
    "jaw": {"face_height": 1.0, "lower_face_height": 1.0},
    "smile": {"mouth_width": 1.0, "face_width": 0.7},
    "spread": {"mouth_width": 1.0},
    "rounding": {"upper_vermilion": 0.7, "lower_vermilion": 0.7, "mouth_width": -0.5},
    "protrusion": {"upper_vermilion": 1.0, "lower_vermilion": 1.0, "lip_protrusion": 0.8},
    "separation": {"upper_lip_height": 1.0, "upper_vermilion": 0.5},
}


def sex_group_mix(n_subjects: int) -> list[tuple[str, str]]:
    """(sex, group) of each subject: the paper's mix scaled to n (largest remainders), in a fixed order."""
    total = sum(count for _, count in PAPER_MIX)
    exact = np.array([count * n_subjects / total for _, count in PAPER_MIX])
    counts = np.floor(exact).astype(int)
    for k in np.argsort(-(exact - counts), kind="stable")[: n_subjects - counts.sum()]:
        counts[k] += 1
    return [cell for (cell, _), count in zip(PAPER_MIX, counts) for _ in range(count)]


def _population_stats() -> dict[str, tuple[float, float]]:
    stats = {}
    for name in face.MEASUREMENTS:
        cells = list(face.MEASUREMENT_TABLE[name].values())
        means = np.array([m for m, _ in cells])
        sds = np.array([s for _, s in cells])
        stats[name] = (float(means.mean()), float(np.sqrt((sds ** 2).mean() + means.var())))
    return stats


def shape_style_terms(identity: face.Identity) -> dict[str, float]:
    """s_k: each style gain's shape-driven part, roughly unit variance over the population."""
    stats = _population_stats()
    values = face.all_measurements(identity)
    terms = {}
    for gain, weights in _STYLE_TERMS.items():
        value = sum(w * (values[m] - stats[m][0]) / stats[m][1] for m, w in weights.items())
        terms[gain] = value / np.sqrt(sum(w * w for w in weights.values()))
    return terms


def check_style(style_correlation: float, style_noise: float) -> None:
    if not (0.0 <= style_correlation <= 1.0) or not np.isfinite(style_correlation):
        raise OmoteError(f"style_correlation must be in [0, 1], got {style_correlation}")
    if not (0.0 <= style_noise <= 1.0) or not np.isfinite(style_noise):
        raise OmoteError(f"style_noise must be in [0, 1], got {style_noise}")


def subject_style(identity: face.Identity, rng: np.random.Generator, style_correlation: float = DEFAULT_STYLE_CORRELATION,
                  style_noise: float = DEFAULT_STYLE_NOISE) -> PostureStyle:
    """A subject's posture style: part shape-driven, part idiosyncratic (see the module docstring)."""
    check_style(style_correlation, style_noise)
    terms = shape_style_terms(identity)
    idiosyncratic = rng.standard_normal(len(terms))
    own = np.sqrt(max(0.0, 1.0 - style_correlation ** 2))
    gains = {k: float(np.exp(style_noise * (style_correlation * terms[k] + own * e)))
             for k, e in zip(terms, idiosyncratic)}
    return PostureStyle(**gains)


def generate_face(identity: face.Identity, posture: str = "neutral", style: PostureStyle = PostureStyle(),
                  generic: GenericMesh | None = None) -> np.ndarray:
    """One face of an identity in one posture on the generic mesh: (n_vertices, 3) float64 mm."""
    return generate_faces(identity, (posture,), style, generic)[0]


def generate_faces(identity: face.Identity, postures=POSTURES, style: PostureStyle = PostureStyle(),
                   generic: GenericMesh | None = None) -> np.ndarray:
    """Several postures of one identity: (len(postures), n_vertices, 3) float64 mm."""
    postures = [check_posture(p) for p in postures]
    generic = generic or default_generic_mesh()
    neutral, frontal, anatomy = face.face_points(generic.frontal, identity)
    return np.stack([deform(neutral, frontal, anatomy, p, style) for p in postures])


def _age(rng: np.random.Generator) -> int:
    return int(np.clip(round(18 + rng.gamma(2.0, 6.0)), 18, 60))


def generate_database_job(
    n_subjects: int = DEFAULT_SUBJECTS,
    seed: int = DEFAULT_SEED,
    style_correlation: float = DEFAULT_STYLE_CORRELATION,
    style_noise: float = DEFAULT_STYLE_NOISE,
    postures=POSTURES,
    detail_amplitude: float = 0.6,
    generic: GenericMesh | None = None,
    workers: int = 1,
) -> Job[FaceDatabase]:
    """Generator form of :func:`generate_database`: yields Progress after every subject, returns the database.

    workers : processes that generate subjects side by side (1: all in this process). Every subject has a random
        stream of its own (``[seed, k]``), so the database is the same whatever the number of workers. Worker
        processes are spawned, so a script that asks for them needs the ``if __name__ == "__main__":`` guard;
        when they cannot start, the subjects are generated here."""
    if isinstance(n_subjects, bool) or not isinstance(n_subjects, (int, np.integer)) or not 1 <= n_subjects <= 5000:
        raise OmoteError(f"n_subjects must be a whole number in [1, 5000], got {n_subjects!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise OmoteError(f"seed must be a non-negative whole number, got {seed!r}")
    check_style(style_correlation, style_noise)
    if not 0 <= detail_amplitude <= 3:
        raise OmoteError(f"detail_amplitude must be in [0, 3] mm, got {detail_amplitude}")
    postures = tuple(check_posture(p) for p in postures)
    if not postures or len(set(postures)) != len(postures):
        raise OmoteError("postures must be a non-empty list of distinct posture names")
    generic = generic or default_generic_mesh()
    cells = sex_group_mix(int(n_subjects))
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(cells))  # mix the cells over the subject ids
    n = generic.template.n_vertices
    shapes = np.empty((len(cells) * len(postures), n, 3), dtype=np.float32)
    subjects, names, metadata = [], [], {}
    spec = _SubjectSpec(int(seed), float(style_correlation), float(style_noise), float(detail_amplitude), postures)
    yield Progress(0.0, f"generating {len(cells)} subjects")
    subject_cells = [cells[i] for i in order]
    for k, (faces, record) in enumerate((yield from _subjects_in_order(spec, subject_cells, generic, workers))):
        subject = f"S{k:03d}"
        shapes[k * len(postures): (k + 1) * len(postures)] = faces
        subjects += [subject] * len(postures)
        names += list(postures)
        metadata[subject] = record
    provenance = {"generator": "core.synth.generate", "n_subjects": int(n_subjects), "seed": int(seed),
                  "style_correlation": float(style_correlation), "style_noise": float(style_noise),
                  "detail_amplitude": float(detail_amplitude), "template": generic.template.name}
    return FaceDatabase(generic.template, shapes, subjects, names, metadata, provenance)


@dataclass(frozen=True)
class _SubjectSpec:
    seed: int
    style_correlation: float
    style_noise: float
    detail_amplitude: float
    postures: tuple[str, ...]


def _generate_subject(spec: _SubjectSpec, k: int, sex: str, group: str,
                      generic: GenericMesh | None) -> tuple[np.ndarray, dict]:
    """Subject k's faces in every posture, float32, and its metadata row (the same in any process)."""
    generic = generic or default_generic_mesh()
    subject_rng = np.random.default_rng([spec.seed, k])
    identity = face.sample_identity(subject_rng, sex, group, age=_age(subject_rng))
    identity = face.Identity(identity.sex, identity.group, identity.measurements, identity.age,
                             identity.detail_seed, spec.detail_amplitude)
    style = subject_style(identity, subject_rng, spec.style_correlation, spec.style_noise)
    faces = generate_faces(identity, spec.postures, style, generic).astype(np.float32)
    record = {"sex": sex, "group": group, "age": identity.age, "notes": "synthetic (core.synth.generate)",
              "measurements": {m: round(v, 2) for m, v in identity.measurements.items()},
              "style": {g: round(getattr(style, g), 4) for g in _STYLE_TERMS}}
    return faces, record


def _generate_chunk(spec: _SubjectSpec, first: int, cells: list[tuple[str, str]],
                    generic: GenericMesh | None) -> list[tuple[np.ndarray, dict]]:
    return [_generate_subject(spec, first + j, sex, group, generic) for j, (sex, group) in enumerate(cells)]


def _subjects_in_order(spec: _SubjectSpec, cells: list[tuple[str, str]], generic: GenericMesh, workers: int):
    """Yield Progress while every subject is generated (in worker processes when there are many); return the list
    of (faces, metadata) in subject order. Stopping the job (closing the generator) cancels what is queued."""
    workers = max(1, min(int(workers), len(cells)))
    results: list[tuple[np.ndarray, dict]] = []
    if workers > 1:
        try:
            parts = yield from _subjects_in_workers(spec, cells, generic, workers)
        except (BrokenProcessPool, OSError) as error:  # workers cannot start (an unguarded script, no semaphores)
            log.warning("generating in this process: the worker processes failed (%s)", error)
        else:
            return [subject for part in parts for subject in part]
    for k, (sex, group) in enumerate(cells):
        results.append(_generate_subject(spec, k, sex, group, generic))
        yield Progress((k + 1) / len(cells), f"subject S{k:03d} ({sex}, {group})")
    return results


def _subjects_in_workers(spec: _SubjectSpec, cells: list[tuple[str, str]], generic: GenericMesh, workers: int):
    """:func:`_subjects_in_order` in `workers` spawned processes, a few subjects per task; returns the tasks'
    results in subject order."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    shipped = generic is default_generic_mesh()
    chunk = 2  # small tasks: the first progress comes soon after the workers start
    starts = list(range(0, len(cells), chunk))
    done = [None] * len(starts)
    finished = 0
    # spawn: a child never inherits the caller's threads (a Qt application, BLAS pools)
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = {pool.submit(_generate_chunk, spec, first, cells[first:first + chunk],
                               None if shipped else generic): i for i, first in enumerate(starts)}
        for future in as_completed(futures):
            i = futures[future]
            done[i] = future.result()
            finished += len(done[i])
            yield Progress(finished / len(cells), f"{finished} of {len(cells)} subjects")
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return done


def generate_database(n_subjects: int = DEFAULT_SUBJECTS, seed: int = DEFAULT_SEED,
                      style_correlation: float = DEFAULT_STYLE_CORRELATION, style_noise: float = DEFAULT_STYLE_NOISE,
                      postures=POSTURES, detail_amplitude: float = 0.6,
                      progress: Callable[[Progress], object] | None = None) -> FaceDatabase:
    """A synthetic FaceDatabase: n_subjects x postures on the default template, deterministic by seed."""
    return run(generate_database_job(n_subjects, seed, style_correlation, style_noise, postures, detail_amplitude),
               progress)


def default_database_path() -> Path:
    """Where the demo database lives: ``cache_dir()/databases/default-v1``."""
    from core.resources import cache_dir

    return cache_dir() / "databases" / DEFAULT_DATABASE


def _matches_default_template(folder: Path) -> bool:
    """Whether the database in `folder` is on the shipped default template. Its template files are compared with the
    shipped ones byte for byte (milliseconds: this runs at every start of the app; a database saves its template
    with the same writer); without shipped files (the template is then built), vertices and triangles are."""
    from core.resources import resources_dir

    shipped = resources_dir() / "templates" / "default"
    names = ("template.json", "template.ply")
    if all((shipped / name).is_file() for name in names):
        return all((folder / "template" / name).is_file()
                   and filecmp.cmp(shipped / name, folder / "template" / name, shallow=False) for name in names)
    try:
        cached = FaceDatabase.load(folder).template
    except (OmoteError, OSError, ValueError):
        return False
    current = default_generic_mesh().template
    return (cached.n_vertices == current.n_vertices and np.array_equal(cached.faces, current.faces)
            and np.allclose(cached.vertices, current.vertices, atol=1e-3))


def default_database_job() -> Job[Path]:
    """Generator form of :func:`ensure_default_database`: yields Progress while the demo database (187 subjects,
    seed 0) is generated on first use, atomically, and returns its folder (at once when it is cached).

    A cached database made on another generic mesh (an older Omote's template) is replaced: every shape prior,
    estimate and fit of the demo must be in the shipped template's topology."""
    target = default_database_path()
    yield Progress(0.0, "checking the demo database")
    if (target / "database.json").is_file():
        if _matches_default_template(target):
            return target
        stale = Path(tempfile.mkdtemp(prefix=".stale-default-", dir=target.parent))
        os.replace(target, stale / target.name)
        shutil.rmtree(stale, ignore_errors=True)
    elif target.is_dir() and any(target.iterdir()):
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    database = yield from scaled(generate_database_job(DEFAULT_SUBJECTS, DEFAULT_SEED, workers=os.cpu_count() or 1),
                                 0.0, 0.95,
                                 "preparing the demo database (first use): ")
    yield Progress(0.95, "preparing the demo database (first use): saving")
    database.save(target)  # atomic: a killed first use leaves no half database (its staging goes next time)
    yield Progress(1.0, "demo database ready")
    return target


def ensure_default_database(progress: Callable[[Progress], object] | None = None) -> Path:
    """The demo database's folder, generated on first use (:func:`default_database_job`)."""
    return run(default_database_job(), progress)
