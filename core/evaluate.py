"""Leave-one-subject-out evaluation of expression estimation, with baselines and nested tuning.

Protocol: for each subject, all of its shapes are removed; the PCA model is rebuilt exactly from the rest (through
:class:`core.pca.ShapeSet`, whose Gram matrix is computed once); the subject's postures are estimated from its own
neutral; each estimate is compared with the subject's true posture. Errors are per-vertex Euclidean distances in mm
over the template's ``face`` region; ``relative`` is the summed error over the summed size of the true expression
change (|true posture - true neutral| per vertex), so 1.0 means "as far off as not moving at all".

Methods (each also with ``+detail``: the estimated change added to the input itself instead of to its PCA
reconstruction):

* ``paper``: 5 neighbours, weights 0.50/0.25/0.10/0.10/0.05, Euclidean distance in PC space (Kuratate).
* ``mean-delta``: the average posture-minus-neutral change of the training subjects, in shape space. The baseline
  any method must beat.
* ``nearest``: the single nearest neighbour's change.
* ``uniform-knn`` / ``inverse-distance-knn``: k neighbours (``n_neighbours``), equal or 1/d weights.
* ``ridge``: per posture, ridge regression from neutral coefficients to posture-change coefficients; the ridge
  strength is chosen on the training subjects by their closed-form leave-one-out error.
* ``tuned``: components, neighbours and weights chosen per held-out subject by an inner leave-one-out over the
  training subjects only (nested, so the reported error is honest). The inner loop scores candidates by squared
  error in the outer model's PC space (equal to the squared shape error inside that subspace). Keep-detail is not
  tuned but fixed by the variant: the inner subjects belong to the outer model, so their detail outside it cannot
  be seen there and the inner loop would wrongly find keeping detail worthless.

Neighbour candidates are the training subjects with a neutral and every posture being estimated, exactly as in
:class:`core.estimate.ExpressionEstimator`, so the ``paper`` result for a subject equals what the estimator gives
for that subject held out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from core.database import FaceDatabase
from core.errors import OmoteError
from core.estimate import PAPER_WEIGHTS, nearest_neighbours, neighbour_weights
from core.pca import ShapeSet
from core.progress import Progress
from core.safefile import write_text_atomic


class EvaluationError(OmoteError):
    """The evaluation cannot run with this database or these settings."""


BASE_METHODS = ("paper", "mean-delta", "nearest", "uniform-knn", "inverse-distance-knn", "ridge", "tuned")
METHODS = tuple(m for base in BASE_METHODS for m in (base, f"{base}+detail"))
DEFAULT_COMPONENT_SWEEP = (10, 20, 30, 50, 75, 100)
DEFAULT_NEIGHBOUR_SWEEP = (1, 2, 3, 5, 8, 12, 20)
RIDGE_STRENGTHS = np.geomspace(1e-3, 1e3, 13)  # times the mean eigenvalue of the training neutrals' scatter


@dataclass(frozen=True)
class ErrorSummary:
    mean_mm: float
    median_mm: float
    p95_mm: float
    relative: float

    @classmethod
    def of(cls, errors: np.ndarray, change_sizes: np.ndarray) -> "ErrorSummary":
        total_change = float(change_sizes.sum())
        return cls(
            float(errors.mean()), float(np.median(errors)), float(np.percentile(errors, 95)),
            float(errors.sum() / total_change) if total_change > 0 else float("nan"),
        )

    def to_json(self) -> dict:
        return {k: round(v, 5) for k, v in self.__dict__.items()}


@dataclass
class EvaluationReport:
    """methods: name -> {"overall": ErrorSummary, "postures": {posture: ErrorSummary}}.
    subject_errors: name -> subject -> posture -> mean error (mm). vertex_errors: name -> (N,) mean error per vertex
    (NaN outside the face region). sweeps: {"components": {k: mean_mm}, "neighbours": {n: mean_mm}}.
    tuned_choices: "k=..,n=..,weights=..,detail=.." -> how many subjects it was chosen for.
    """

    methods: dict[str, dict]
    subject_errors: dict[str, dict[str, dict[str, float]]]
    vertex_errors: dict[str, np.ndarray]
    sweeps: dict[str, dict[int, float]]
    settings: dict
    tuned_choices: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> dict:
        return {
            "settings": self.settings,
            "methods": {
                name: {"overall": r["overall"].to_json(), "postures": {p: s.to_json() for p, s in r["postures"].items()}}
                for name, r in self.methods.items()
            },
            "sweeps": {kind: {str(k): round(v, 5) for k, v in values.items()} for kind, values in self.sweeps.items()},
            "tuned_choices": self.tuned_choices,
            "subjects": {
                name: {s: {p: round(e, 5) for p, e in postures.items()} for s, postures in subjects.items()}
                for name, subjects in self.subject_errors.items()
            },
        }


def estimator_options(method: str, n_components: int, n_neighbours: int) -> dict | None:
    """The ExpressionEstimator settings that reproduce `method`, or None for methods it cannot express
    (mean-delta, ridge, tuned). Keys: n_components, n_neighbours, weights, keep_detail."""
    base, _, detail = method.partition("+")
    table = {"paper": (5, "paper"), "nearest": (1, "uniform"), "uniform-knn": (n_neighbours, "uniform"),
             "inverse-distance-knn": (n_neighbours, "inverse-distance")}
    if base not in table:
        return None
    n, weights = table[base]
    return {"n_components": n_components, "n_neighbours": n, "weights": weights, "keep_detail": detail == "detail"}


def _check_methods(methods: Sequence[str]) -> tuple[str, ...]:
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise EvaluationError(f"unknown method(s) {', '.join(unknown)}; methods are {', '.join(METHODS)}")
    return tuple(dict.fromkeys(methods))


DEFAULT_COMPONENTS = 50


def _complete_subjects(database: FaceDatabase) -> list[str]:
    """The subjects that have a neutral and every other posture of `database`."""
    postures = [p for p in database.posture_names if p != "neutral"]
    return [s for s in database.subject_ids if all(database.has(s, p) for p in ("neutral", *postures))]


def evaluation_defaults(database: FaceDatabase, n_components: int | None = None,
                        neighbour_sweep: Sequence[int] | None = None) -> tuple[int, tuple[int, ...], list[str]]:
    """(components, neighbour sweep, notes): the given values unchanged, and for those not given (None) the
    defaults cut to what `database` holds (a held-out subject has one subject fewer as neighbours, and a held-out
    model one fewer shape than the rest), with one note per default that was cut."""
    notes = []
    if neighbour_sweep is None:
        available = len(_complete_subjects(database)) - 1
        neighbour_sweep = tuple(n for n in DEFAULT_NEIGHBOUR_SWEEP if n <= available) or DEFAULT_NEIGHBOUR_SWEEP
        if neighbour_sweep != DEFAULT_NEIGHBOUR_SWEEP:
            notes.append(f"neighbours sweep {','.join(map(str, neighbour_sweep))} (the default cut to the "
                         f"{available} neighbours a held-out subject has)")
    if n_components is None:
        n_components = DEFAULT_COMPONENTS
        subjects = database.subject_ids
        if len(subjects) > 1:
            rows_left = len(database.select(exclude_subjects=[subjects[0]])) - 1
            if 1 <= rows_left < n_components:
                n_components = rows_left
                notes.append(f"{n_components} components (the default {DEFAULT_COMPONENTS} cut to what a "
                             "held-out model has)")
    return n_components, tuple(neighbour_sweep), notes


def evaluate(
    database: FaceDatabase,
    methods: Sequence[str] = METHODS,
    n_components: int | None = DEFAULT_COMPONENTS,
    n_neighbours: int = 5,
    component_sweep: Sequence[int] = DEFAULT_COMPONENT_SWEEP,
    neighbour_sweep: Sequence[int] | None = None,
    subjects: Sequence[str] | None = None,
    shape_set: ShapeSet | None = None,
):
    """Run the leave-one-subject-out protocol; a generator yielding Progress and returning an EvaluationReport.

    n_components, neighbour_sweep : None for the defaults fitted to the database (:func:`evaluation_defaults`).
    subjects : the subjects to hold out in turn (default: every subject with a neutral and another posture).
    shape_set : a prepared ShapeSet over all of `database`'s shapes (the app has one), to skip its Gram matrix.
    The sweeps use the ``paper`` method over components and ``inverse-distance-knn`` over neighbours.
    """
    methods = _check_methods(methods)
    postures = [p for p in database.posture_names if p != "neutral"]
    if not postures:
        raise EvaluationError("the database has only neutral shapes: there is nothing to evaluate")
    n_components, neighbour_sweep, _ = evaluation_defaults(database, n_components, neighbour_sweep)
    region = database.template.region("face")
    all_subjects = database.subject_ids
    complete = _complete_subjects(database)
    if subjects is None:
        subjects = [s for s in all_subjects if database.has(s, "neutral") and len(database.postures_of(s)) > 1]
    unknown = [s for s in subjects if s not in database.metadata]
    if unknown:
        raise EvaluationError(f"unknown subject(s): {', '.join(unknown)}")
    needed = max([n_neighbours, len(PAPER_WEIGHTS), *neighbour_sweep])
    if len(complete) - 1 < needed:
        raise EvaluationError(
            f"{len(complete)} subjects have every posture; holding one out leaves fewer than the {needed} "
            "neighbours the methods and sweeps need"
        )
    rows_left = len(database.select(exclude_subjects=[subjects[0]])) - 1
    k_max = min(max([n_components, *component_sweep]), rows_left)
    component_sweep = sorted({k for k in component_sweep if k <= k_max})
    if n_components > k_max:
        raise EvaluationError(f"{n_components} components asked for, but the held-out models have at most {k_max}")

    if shape_set is None:
        yield Progress(0.0, "computing the Gram matrix of all shapes")
        shape_set = ShapeSet(database.shapes)
    elif shape_set.n_shapes != database.n_shapes:
        raise EvaluationError("the prepared shape set does not match the database")
    shapes = database.shapes
    faces_n = database.n_vertices
    index = {(s, p): database.index(s, p) for s in all_subjects for p in database.postures_of(s)}
    # shape-space posture changes, for mean-delta: sums over every subject that has the posture
    change_sum = {p: np.zeros((faces_n, 3)) for p in postures}
    change_count = {p: 0 for p in postures}
    for s in all_subjects:
        if not database.has(s, "neutral"):
            continue
        neutral = np.asarray(shapes[index[(s, "neutral")]], dtype=np.float64)
        for p in postures:
            if (s, p) in index:
                change_sum[p] += np.asarray(shapes[index[(s, p)]], dtype=np.float64) - neutral
                change_count[p] += 1

    variants = set(methods)
    track = list(methods)
    errors: dict[str, dict[str, list[np.ndarray]]] = {m: {p: [] for p in postures} for m in track}
    changes: dict[str, list[np.ndarray]] = {p: [] for p in postures}
    vertex_sums = {m: np.zeros(len(region)) for m in track}
    vertex_counts = {m: 0 for m in track}
    subject_errors: dict[str, dict[str, dict[str, float]]] = {m: {} for m in track}
    sweep_components = {k: [] for k in component_sweep}
    sweep_neighbours = {n: [] for n in neighbour_sweep}
    tuned_choices: dict[str, int] = {}

    smallest_rank = k_max
    for number, subject in enumerate(subjects):
        yield Progress(0.02 + 0.96 * number / len(subjects), f"holding out {subject} ({number + 1}/{len(subjects)})")
        rows = database.select(exclude_subjects=[subject])
        model, coefficients = shape_set.fit(rows, k_max)
        # A low-rank database (e.g. sampled from a morphable model) can have fewer components than asked for; every
        # request is then clamped to what the held-out model has, and the report says so.
        available = model.n_components
        smallest_rank = min(smallest_rank, available)
        training = [s for s in complete if s != subject]
        neutral_rows = [index[(s, "neutral")] for s in training]
        training_neutrals = coefficients[neutral_rows]  # (T, k_max)
        training_changes = np.stack(
            [coefficients[[index[(s, p)] for s in training]] - training_neutrals for p in postures]
        )  # (P, T, k_max)
        true_neutral = np.asarray(shapes[index[(subject, "neutral")]], dtype=np.float64)
        beta_full = coefficients[index[(subject, "neutral")]]
        own = [p for p in postures if (subject, p) in index]
        truths = {p: np.asarray(shapes[index[(subject, p)]], dtype=np.float64) for p in own}
        for p in own:
            changes[p].append(np.linalg.norm(truths[p] - true_neutral, axis=1)[region])

        # Everything below works on the face region only, all postures at once.
        own_index = [postures.index(p) for p in own]
        truth_region = np.stack([truths[p][region] for p in own])  # (P', R, 3)
        neutral_region = true_neutral[region].ravel()
        components = model.components.reshape(available, faces_n, 3)[:, region].reshape(available, -1)
        mean_region = model.mean.reshape(faces_n, 3)[region].ravel()

        def errors_of(k: int, deltas: np.ndarray, keep_detail: bool) -> np.ndarray:
            """Per-vertex errors (P', R) of the estimates from coefficient changes `deltas` (P, k)."""
            k = min(k, available)
            changes_k = deltas[own_index]
            if keep_detail:
                estimated = neutral_region + changes_k @ components[:k]
            else:
                estimated = mean_region + (beta_full[:k] + changes_k) @ components[:k]
            return _vertex_distances(estimated.reshape(truth_region.shape), truth_region)

        def neighbour_changes(k: int, n: int, weights) -> np.ndarray:
            k = min(k, available)
            order, _, weight = nearest_neighbours(beta_full[:k], training_neutrals[:, :k], n, weights)
            return np.einsum("t,ptk->pk", weight, training_changes[:, order, :k])  # (P, k)

        method_errors: dict[str, np.ndarray] = {}
        for base in BASE_METHODS:
            wanted = [v for v in (base, f"{base}+detail") if v in variants]
            if not wanted or base == "tuned":
                continue
            if base == "mean-delta":
                # shape-space mean change of the other subjects (their sum minus this subject's own change)
                mean_change = np.stack([
                    (change_sum[p][region] - (truths[p] - true_neutral)[region]) / (change_count[p] - 1) for p in own
                ])
                for variant in wanted:
                    if variant.endswith("+detail"):
                        start_region = true_neutral[region]
                    else:
                        k = min(n_components, available)
                        start_region = (mean_region + beta_full[:k] @ components[:k]).reshape(-1, 3)
                    method_errors[variant] = _vertex_distances(start_region + mean_change, truth_region)
                continue
            if base == "ridge":
                k = min(n_components, available)
                deltas = _ridge_changes(training_neutrals[:, :k], training_changes[:, :, :k], beta_full[:k])
            else:
                options = estimator_options(base, n_components, n_neighbours)
                deltas = neighbour_changes(n_components, options["n_neighbours"], options["weights"])
            for variant in wanted:
                method_errors[variant] = errors_of(n_components, deltas, variant.endswith("+detail"))
        tuned = [v for v in ("tuned", "tuned+detail") if v in variants]
        if tuned:
            sweep = sorted({min(k, available) for k in component_sweep})
            choices = _tune(training_neutrals, training_changes, sweep, neighbour_sweep)
            for variant in tuned:
                detail = variant.endswith("+detail")
                k, n, weights = choices[detail]
                key = f"{variant}: k={k}, n={n}, weights={weights}"
                tuned_choices[key] = tuned_choices.get(key, 0) + 1
                method_errors[variant] = errors_of(k, neighbour_changes(k, n, weights), detail)

        for method in track:
            e = method_errors[method]
            for row, p in enumerate(own):
                errors[method][p].append(e[row].astype(np.float32))
            subject_errors[method][subject] = {p: float(e[row].mean()) for row, p in enumerate(own)}
            vertex_sums[method] += e.sum(axis=0)
            vertex_counts[method] += len(own)
        for k in component_sweep:
            sweep_components[k].append(errors_of(k, neighbour_changes(k, 5, "paper"), False).mean(axis=1).mean())
        for n in neighbour_sweep:
            deltas = neighbour_changes(n_components, n, "inverse-distance")
            sweep_neighbours[n].append(errors_of(n_components, deltas, False).mean(axis=1).mean())

    yield Progress(0.99, "summarising")
    results = {}
    for method in track:
        per_posture = {
            p: ErrorSummary.of(np.concatenate(errors[method][p]), np.concatenate(changes[p]))
            for p in postures if errors[method][p]
        }
        overall = ErrorSummary.of(
            np.concatenate([e for p in postures for e in errors[method][p]]),
            np.concatenate([c for p in postures for c in changes[p]]),
        )
        results[method] = {"overall": overall, "postures": per_posture}
    vertex_errors = {}
    for method in track:
        full = np.full(database.n_vertices, np.nan)
        full[region] = vertex_sums[method] / max(vertex_counts[method], 1)
        vertex_errors[method] = full
    settings = {
        "subjects": len(subjects), "shapes": database.n_shapes, "vertices": database.n_vertices,
        "n_components": n_components, "n_neighbours": n_neighbours, "smallest_model_rank": smallest_rank, "paper_weights": list(PAPER_WEIGHTS),
        "postures": postures, "region_vertices": int(len(region)), "template": database.template.name,
    }
    yield Progress(1.0, "done")
    return EvaluationReport(
        results, subject_errors, vertex_errors,
        {"components": {k: float(np.mean(v)) for k, v in sweep_components.items()},
         "neighbours": {n: float(np.mean(v)) for n, v in sweep_neighbours.items()}},
        settings, tuned_choices,
    )


def _vertex_distances(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-vertex Euclidean distances of (..., R, 3) arrays -> (..., R)."""
    difference = estimated - truth
    return np.sqrt(np.einsum("...i,...i->...", difference, difference))


def _ridge_changes(neutrals: np.ndarray, changes: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """Ridge regression from neutral coefficients (T, k) to posture changes (P, T, k), evaluated at beta (k,).

    The strength is chosen per posture among RIDGE_STRENGTHS (scaled by the mean eigenvalue of the centred neutrals'
    scatter) by the closed-form leave-one-out residual. Returns (P, k).
    """
    x_mean = neutrals.mean(axis=0)
    x = neutrals - x_mean
    u, singular, vt = np.linalg.svd(x, full_matrices=False)
    scale = float(np.mean(singular**2))
    predictions = []
    for y in changes:
        y_mean = y.mean(axis=0)
        yc = y - y_mean
        uty = u.T @ yc
        best = None
        for strength in RIDGE_STRENGTHS * scale:
            shrink = singular**2 / (singular**2 + strength)
            fitted = u @ (shrink[:, None] * uty)
            leverage = (u**2) @ shrink + 1.0 / len(x)
            residual = (yc - fitted) / (1.0 - leverage)[:, None]
            score = float((residual**2).sum())
            if best is None or score < best[0]:
                best = (score, strength)
        strength = best[1]
        coefficients = vt.T @ ((singular / (singular**2 + strength))[:, None] * uty)  # (k, k)
        predictions.append(y_mean + (beta - x_mean) @ coefficients)
    return np.array(predictions)


def _tune(
    neutrals: np.ndarray,
    changes: np.ndarray,
    component_sweep: Sequence[int],
    neighbour_sweep: Sequence[int],
) -> dict[bool, tuple[int, int, str]]:
    """Choose (components, neighbours, weights) by leave-one-out over the training subjects, for each keep_detail.

    neutrals : (T, K) training neutral coefficients; changes : (P, T, K) their posture changes, in the outer model.
    The score is the squared error in the outer model's K-dimensional PC space. Returns {keep_detail: choice}.
    """
    n_subjects = len(neutrals)
    sweep = [n for n in neighbour_sweep if n <= n_subjects - 1]
    n_max = max(sweep)
    # squared neutral-to-neutral distances over the first k components, for every k at once
    squared = np.cumsum((neutrals[:, None, :] - neutrals[None, :, :]) ** 2, axis=2)  # (T, T, K)
    best: dict[bool, tuple] = {}
    for k in component_sweep:
        distances = np.sqrt(squared[:, :, k - 1])
        np.fill_diagonal(distances, np.inf)
        order = np.argsort(distances, axis=1, kind="stable")[:, :n_max]  # (T, n_max)
        ordered_distances = np.take_along_axis(distances, order, axis=1)
        gathered = changes[:, order, :k]  # (P, T, n_max, k)
        # Inside the first k components the error is (estimated change - true change) either way; beyond k it does
        # not depend on the neighbours: the true change there, plus the neutral's own part when the estimate starts
        # from the k-component reconstruction instead of from the input.
        beyond = {True: float((changes[:, :, k:] ** 2).sum()),
                  False: float(((neutrals[None, :, k:] + changes[:, :, k:]) ** 2).sum())}
        for n in sweep:
            schemes = ["uniform", "inverse-distance"] + (["paper"] if n <= len(PAPER_WEIGHTS) else [])
            for scheme in schemes:
                weight = neighbour_weights(ordered_distances[:, :n], scheme)  # (T, n)
                delta = np.einsum("tn,ptnk->ptk", weight, gathered[:, :, :n])
                inside = float(((changes[:, :, :k] - delta) ** 2).sum())
                for detail in (False, True):
                    score = inside + beyond[detail]
                    if detail not in best or score < best[detail][0] - 1e-9 * abs(score):
                        best[detail] = (score, (k, n, scheme))
    return {detail: choice for detail, (_, choice) in best.items()}


# -- reports ---------------------------------------------------------------------------------------------------------


def report_markdown(report: EvaluationReport) -> str:
    """The report as Markdown tables: overall per method, then mean error per posture per method."""
    settings = report.settings
    lines = [
        "# Leave-one-subject-out evaluation",
        "",
        f"{settings['subjects']} subjects held out in turn; {settings['shapes']} shapes of {settings['vertices']} "
        f"vertices; {settings['n_components']} components; {settings['n_neighbours']} neighbours for the k-NN "
        f"methods; errors per vertex in mm over the face region ({settings['region_vertices']} vertices). "
        "`relative` = summed error / summed size of the true expression change.",
        "",
    ]
    if settings.get("smallest_model_rank", 10**9) < max([settings["n_components"], *report.sweeps.get("components", {})]):
        lines += [f"The held-out models have as few as {settings['smallest_model_rank']} components (the rank of the "
                  "data); larger component counts were clamped to that.", ""]
    lines += [
        "## Overall",
        "",
        "| method | mean mm | median mm | p95 mm | relative |",
        "| --- | ---: | ---: | ---: | ---: |",
    ]
    ranked = sorted(report.methods.items(), key=lambda item: item[1]["overall"].mean_mm)
    for name, result in ranked:
        o = result["overall"]
        lines.append(f"| {name} | {o.mean_mm:.3f} | {o.median_mm:.3f} | {o.p95_mm:.3f} | {o.relative:.3f} |")
    postures = settings["postures"]
    lines += ["", "## Mean error per posture (mm)", "", "| method | " + " | ".join(postures) + " |",
              "| --- |" + " ---: |" * len(postures)]
    for name, result in ranked:
        cells = [f"{result['postures'][p].mean_mm:.3f}" if p in result["postures"] else "" for p in postures]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    for kind, label in (("components", "components (paper method)"), ("neighbours", "neighbours (inverse-distance k-NN)")):
        values = report.sweeps.get(kind, {})
        if values:
            lines += ["", f"## Mean error against {label}", "", f"| {kind} | mean mm |", "| ---: | ---: |"]
            lines += [f"| {k} | {v:.3f} |" for k, v in values.items()]
    if report.tuned_choices:
        lines += ["", "## Settings chosen by the nested tuning", "", "| setting | subjects |", "| --- | ---: |"]
        lines += [f"| {k} | {v} |" for k, v in sorted(report.tuned_choices.items(), key=lambda kv: -kv[1])]
    return "\n".join(lines) + "\n"


def write_report(report: EvaluationReport, folder, database: FaceDatabase) -> list:
    """Write report.json, report.md and the PNG plots into `folder`; returns the paths written.

    The per-vertex error map is drawn on the mean neutral face of `database`.
    """
    import json
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.tri import Triangulation

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    neutrals = database.select(postures=["neutral"])
    mean_shape = np.asarray(database.shapes[neutrals], dtype=np.float64).mean(axis=0)
    faces = database.faces
    written = []
    write_text_atomic(folder / "report.json", json.dumps(report.to_json(), indent=1))
    write_text_atomic(folder / "report.md", report_markdown(report))
    written += [folder / "report.json", folder / "report.md"]

    postures = report.settings["postures"]
    names = list(report.methods)
    figure, axes = plt.subplots(figsize=(max(8, len(postures) * 1.3), 4.8))
    width = 0.8 / len(names)
    colours = plt.get_cmap("tab20")(np.linspace(0, 1, len(names)))
    for i, name in enumerate(names):
        values = [report.methods[name]["postures"].get(p).mean_mm if p in report.methods[name]["postures"] else 0
                  for p in postures]
        axes.bar(np.arange(len(postures)) + i * width - 0.4 + width / 2, values, width, label=name, color=colours[i])
    axes.set_xticks(np.arange(len(postures)), postures)
    axes.set_ylabel("mean error (mm)")
    axes.set_title("Error per posture per method (leave one subject out)")
    axes.legend(fontsize=7, ncol=2)
    figure.tight_layout()
    figure.savefig(folder / "error_per_posture.png", dpi=110)
    plt.close(figure)
    written.append(folder / "error_per_posture.png")

    for kind, label in (("components", "components (paper method)"), ("neighbours", "neighbours (inverse-distance)")):
        values = report.sweeps.get(kind)
        if not values:
            continue
        figure, axes = plt.subplots(figsize=(5.5, 3.8))
        axes.plot(list(values), list(values.values()), "o-")
        axes.set_xlabel(label)
        axes.set_ylabel("mean error (mm)")
        axes.set_title(f"Error against {kind}")
        axes.grid(alpha=0.3)
        figure.tight_layout()
        figure.savefig(folder / f"error_vs_{kind}.png", dpi=110)
        plt.close(figure)
        written.append(folder / f"error_vs_{kind}.png")

    best = min(report.methods, key=lambda n: report.methods[n]["overall"].mean_mm)
    show = [m for m in dict.fromkeys(["paper", "mean-delta", best]) if m in report.vertex_errors]
    figure, axes = plt.subplots(1, len(show), figsize=(4.2 * len(show), 4.8))
    axes = np.atleast_1d(axes)
    top = np.nanpercentile(np.concatenate([report.vertex_errors[m] for m in show]), 99)
    # Front view, far triangles first so the nose is drawn over the cheeks.
    depth = mean_shape[faces, 2].mean(axis=1)
    order = np.argsort(depth)
    triangulation = Triangulation(mean_shape[:, 0], mean_shape[:, 1], np.asarray(faces)[order])
    for ax, name in zip(axes, show):
        values = np.nan_to_num(report.vertex_errors[name], nan=0.0)
        image = ax.tripcolor(triangulation, values, shading="gouraud", cmap="inferno", vmin=0, vmax=top)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(f"{name}: mean {report.methods[name]['overall'].mean_mm:.2f} mm", fontsize=10)
    figure.colorbar(image, ax=list(axes), shrink=0.8, label="mean error per vertex (mm)")
    figure.savefig(folder / "vertex_error_map.png", dpi=110)
    plt.close(figure)
    written.append(folder / "vertex_error_map.png")
    return written
