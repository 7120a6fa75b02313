"""Benchmark: fitting the template to simulated raw scans, against trimesh.registration.nricp_amberg.

Scans: core.synth.generate subjects in the nine postures, core.synth.scan raw scans (noise, spikes, holes, neck,
hair cap, stray islands, two overlapping camera sheets, random pose, unit cycling mm/cm/m). No cleanup is run:
Omote's fit ignores scan pieces that carry no annotation and rejects far / back-facing / boundary closest points.
The annotation is a perfect annotator's: all 14 landmarks and every feature line's truth chain (as a curve: the fit
only uses its shape and the landmarks on it, not which point is which vertex).

Errors: correspondence (fitted vertex to its true position, face region, mm) with its component along the true
surface normal and the tangential rest, split by distance (on the template) to the nearest annotated line or
landmark vertex; surface distance (scan to fit), flipped triangles in the face region and the QA verdict (from the
fit's report); time per fit. trimesh's nricp_amberg runs on the same template and scan, in the same frame (the scan
mapped into the template's frame by Omote's landmark alignment), with the same 14 landmarks, its closest points on
the scan's triangles (use_faces=True, needs rtree).

``--ict N`` also fits N simulated scans of faces sampled from ICT-FaceKit (core.synth.ict -> a database ->
template ``ict`` -> core.synth.scan), read from ../shared/data/ict-facekit or OMOTE_ICT_DIR (never copied); each
scan is of its own ICT subject, and their shape prior (with ``--model both|auto``) is built from
``--ict-prior-subjects`` (60) other ICT subjects: held out as well.

Shape prior (``--model``): ``both`` (default) fits every scan without and with a prior; ``auto`` / ``none`` only one
way; a database folder uses that database's prior. The prior is the demo database's (seed 0, 187 subjects drawn with
``default_rng([0, k])``); the scanned subjects are drawn with ``default_rng(seed)`` (seed 1..N), each with its own
posture style drawn as the database's subjects' are, so none of them is in the prior's training set: held out. The fit uses the prior's
leading ``FitOptions.prior_components`` components (chosen on scans of seeds 21-40, not on the reported 1-20).

p95: the mean of the scans' own 95th percentiles, and the 95th percentile of all their vertex errors pooled.

    python benchmarks/fitting.py --scans 20 --trimesh 3 --ict 9
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from core.fitting import FitOptions, fit
from core.mesh import vertex_normals
from core.synth import face, generate
from core.synth.scan import UNIT_SCALE, synthesize_scan

NEAR_MM = 10.0


def make_scan(template, seed):
    rng = np.random.default_rng(seed)
    identity = face.sample_identity(rng, "female" if seed % 2 else "male", ("asian", "white", "black")[seed % 3])
    style = generate.subject_style(identity, rng)  # the subject's own posture amplitudes, as the database's have
    posture = generate.POSTURES[seed % len(generate.POSTURES)]
    vertices = generate.generate_face(identity, posture, style)
    return posture, synthesize_scan(vertices, template, seed=seed, unit=("mm", "cm", "m")[seed % 3])


FIT_OVERRIDES: dict = {}  # FitOptions fields set from the command line (--prior-max-residual)
KEY_LANDMARKS = ("eye_outer_left", "eye_outer_right", "eye_inner_left", "eye_inner_right", "mouth_corner_left",
                 "mouth_corner_right", "nose_tip")


def user_annotation(scan, template, annotator, model=None):
    """What a user's path gives: `detected` (zero clicks: `omote annotate SCAN`) or `five` (the five primary truth
    landmarks given, the detection filling the rest: `omote annotate SCAN --landmarks L`), the proposal unreviewed.
    Returns (landmarks, lines, key landmark errors in mm, detect + annotate seconds, closed openings, the
    annotation's confidence per name: what `omote fit` reads from the file)."""
    from core.annotation import curves
    from core.assist import propose_from_detection_job
    from core.landmarks import detect_landmarks
    from core.progress import run
    from core.template import PRIMARY_LANDMARKS

    start = time.perf_counter()
    detection = detect_landmarks(scan.mesh)
    given = {n: scan.landmarks[n] for n in PRIMARY_LANDMARKS} if annotator == "five" else {}
    proposal = run(propose_from_detection_job(scan.mesh, template, detection, given, model=model))
    elapsed = time.perf_counter() - start
    scale = UNIT_SCALE[scan.unit]
    found = {name: point.position for name, point in proposal.landmarks.items()}  # as refined on the scan
    errors = [float(np.linalg.norm(found[n] - scan.landmarks[n]) / scale) for n in KEY_LANDMARKS]
    raw = detection.landmarks()  # MediaPipe's points as detected
    raw_errors = [float(np.linalg.norm(raw[n] - scan.landmarks[n]) / scale) for n in KEY_LANDMARKS]
    return (found, curves(scan.mesh, proposal, template), (errors, raw_errors), elapsed, proposal.closed_openings,
            proposal.confidence)


def perfect_annotation(scan, template):
    return ({n: scan.landmarks[n] for n in template.landmarks},
            {n: scan.truth_vertices[line.vertex_array()] for n, line in template.feature_lines.items()})


def score(template, vertices_mm, truth_mm, near):
    """Correspondence errors over the face region: mean, p95, normal / tangential means, near / far means."""
    face_ids = template.region("face")
    difference = (vertices_mm - truth_mm)[face_ids]
    normals = vertex_normals(truth_mm, template.faces)[face_ids]
    error = np.linalg.norm(difference, axis=1)
    normal = np.abs(np.einsum("ij,ij->i", difference, normals))
    tangential = np.sqrt(np.maximum(error ** 2 - normal ** 2, 0.0))
    close = near[face_ids]
    return dict(mean=error.mean(), p95=np.percentile(error, 95), normal=normal.mean(), tangential=tangential.mean(),
                near=error[close].mean(), far=error[~close].mean() if (~close).any() else np.nan)


def near_annotation(template):
    annotated = np.unique(np.concatenate([line.vertex_array() for line in template.feature_lines.values()]
                                         + [np.array(list(template.landmarks.values()))]))
    distance, _ = cKDTree(template.vertices[annotated]).query(template.vertices)
    return distance <= NEAR_MM


def run_trimesh(template, scan, result, landmarks):
    import trimesh
    from trimesh.registration import nricp_amberg

    transform = result.scan_to_template
    scan_mm = scan.mesh.vertices @ transform[:3, :3].T + transform[:3, 3]
    source = trimesh.Trimesh(template.vertices, template.faces, process=False)
    target = trimesh.Trimesh(scan_mm, scan.mesh.faces, process=False)
    names = list(landmarks)
    ids = np.array([template.landmarks[n] for n in names])
    goal = np.stack([landmarks[n] for n in names]) @ transform[:3, :3].T + transform[:3, 3]
    start = time.perf_counter()
    deformed = nricp_amberg(source, target, source_landmarks=ids, target_positions=goal, distance_threshold=10.0,
                            use_faces=True)
    return np.asarray(deformed), time.perf_counter() - start


def header():
    print(f"{'seed':>4} {'posture':12} {'unit':4} {'scan_v':>7} {'mean':>5} {'p95':>5} {'norm':>5} {'tang':>5} "
          f"{'near':>5} {'far':>5} {'surf':>5} {'flip':>4} {'new':>4} {'qa':5} {'time':>5} {'prior':>5} | "
          f"trimesh {'mean':>5} {'p95':>5} {'time':>6}")


def truth_flips(template, vertices):
    """(m,) bool over the template's triangles: flipped in the face region by the QA's test (core.fit_quality) in
    `vertices`. The truth of a posed face can have some (ICT's lips roll over); a fit's flip that the truth does not
    have (the ``new`` column) is a fold of the fit."""
    from core.fit_quality import face_triangles, flipped_faces

    inside = np.zeros(len(template.faces), dtype=bool)
    inside[face_triangles(template)] = True
    return flipped_faces(template, vertices) & inside


def prior_column(report):
    """The model fit's RMS distance to the annotation (mm), '-' without a prior, 'x' appended when the fit
    rejected the prior (FitOptions.prior_max_residual_mm)."""
    residual = report.get("shape_prior_residual_mm")
    if residual is None:
        return f"{'-':>5}"
    return f"{residual:4.1f}{'x' if report.get('shape_prior_note') else ' '}"


def fit_scans(template, scans, trimesh_count, model=None, annotator="perfect"):
    near = near_annotation(template)
    rows = []
    header()
    for k, (seed, posture, scan) in enumerate(scans):
        extra = {}
        closed, confidence = (), {}
        if annotator == "perfect":
            landmarks, lines = perfect_annotation(scan, template)
        else:
            try:
                landmarks, lines, key_errors, detect_time, closed, confidence = user_annotation(scan, template,
                                                                                               annotator, model)
            except Exception as error:  # noqa: BLE001 - a scan the detection cannot read counts as a failure
                print(f"{seed:4d} {posture:12} {scan.unit:4} detection/annotation FAILED: {error}", flush=True)
                rows.append(dict(seed=seed, posture=posture, failed=True))
                continue
            extra = dict(landmark_mean=float(np.mean(key_errors[0])), raw_landmark_mean=float(np.mean(key_errors[1])),
                         detect_time=detect_time)
        start = time.perf_counter()
        options = FitOptions(closed_openings=tuple(closed), confidence=confidence, **FIT_OVERRIDES)
        result = fit(scan.mesh, template, landmarks, lines, options, model=model)
        elapsed = time.perf_counter() - start
        transform = result.scan_to_template
        truth_mm = scan.truth_vertices @ transform[:3, :3].T + transform[:3, 3]
        qa = result.report["qa"]
        truth_flipped = truth_flips(template, truth_mm)
        row = dict(seed=seed, posture=posture, surf=result.report["surface_distance_mean_mm"], time=elapsed,
                   flipped=qa["flipped_triangles"], verdict=qa["verdict"],
                   truth_flipped=int(truth_flipped.sum()),
                   new_flipped=int((truth_flips(template, result.vertices) & ~truth_flipped).sum()),
                   errors=np.linalg.norm((result.vertices - truth_mm)[template.region("face")], axis=1),
                   **score(template, result.vertices, truth_mm, near), **extra)
        line = (f"{seed:4d} {posture:12} {scan.unit:4} {scan.mesh.n_vertices:7d} {row['mean']:5.2f} {row['p95']:5.2f}"
                f" {row['normal']:5.2f} {row['tangential']:5.2f} {row['near']:5.2f} {row['far']:5.2f}"
                f" {row['surf']:5.3f} {row['flipped']:4d} {row['new_flipped']:4d} {row['verdict']:5} {elapsed:5.2f}"
                f" {prior_column(result.report)}")
        if extra:
            line += (f" | landmarks {extra['landmark_mean']:5.2f} mm (detected {extra['raw_landmark_mean']:5.2f}), "
                     f"detect+annotate {extra['detect_time']:5.2f} s")
        if k < trimesh_count:
            deformed, trimesh_time = run_trimesh(template, scan, result, landmarks)
            theirs = score(template, deformed, truth_mm, near)
            row.update(t_mean=theirs["mean"], t_p95=theirs["p95"], t_time=trimesh_time)
            line += f" | {row['t_mean']:13.2f} {row['t_p95']:5.2f} {trimesh_time:6.2f}"
        print(line, flush=True)
        rows.append(row)
    summarise(rows)
    return rows


def summarise(rows):
    failed = [r for r in rows if r.get("failed")]
    rows = [r for r in rows if not r.get("failed")]
    if failed:
        print(f"\n{len(failed)} scan(s) FAILED detection or annotation (seeds "
              f"{', '.join(str(r['seed']) for r in failed)}): not in the figures below")
    if not rows:
        return
    print(f"\nper posture (mean over its scans): {'n':>2} {'mean':>5} {'p95':>5} {'tang':>5} {'near':>5} {'far':>5} "
          f"{'surf':>5}")
    for posture in dict.fromkeys(r["posture"] for r in rows):
        group = [r for r in rows if r["posture"] == posture]
        print(f"  {posture:32} {len(group):2d} " + " ".join(f"{np.mean([r[key] for r in group]):5.2f}"
                                                            for key in ("mean", "p95", "tangential", "near", "far"))
              + f" {np.mean([r['surf'] for r in group]):5.3f}")
    pooled = np.concatenate([r["errors"] for r in rows])
    print(f"over {len(rows)} scans: correspondence mean {np.mean([r['mean'] for r in rows]):.2f} mm (target <= 1.0), "
          f"p95 {np.mean([r['p95'] for r in rows]):.2f} mm (mean of the scans' p95; target <= 2.5), p95 of all "
          f"{len(pooled)} vertex errors pooled {np.percentile(pooled, 95):.2f} mm, within {NEAR_MM:g} mm of an annotated "
          f"vertex {np.mean([r['near'] for r in rows]):.2f} mm, farther {np.nanmean([r['far'] for r in rows]):.2f} mm; "
          f"surface distance mean {np.mean([r['surf'] for r in rows]):.3f} mm (target <= 0.3); time per fit "
          f"{np.mean([r['time'] for r in rows]):.2f} s (median {np.median([r['time'] for r in rows]):.2f}, "
          f"max {np.max([r['time'] for r in rows]):.2f})")
    flipped = np.array([r["flipped"] for r in rows])
    verdicts = [r["verdict"] for r in rows]
    new = np.array([r["new_flipped"] for r in rows])
    print(f"flipped triangles in the face region: none in {int((flipped == 0).sum())} of {len(rows)} fits (target: "
          f"all), at most {flipped.max()}, {flipped.sum()} in all (the truth has {sum(r['truth_flipped'] for r in rows)}"
          f" by the same test; ones the truth does not have: none in {int((new == 0).sum())} fits, at most "
          f"{new.max()}, {new.sum()} in all); QA verdicts: "
          + ", ".join(f"{verdicts.count(v)} {v}" for v in ("pass", "check", "fail") if v in verdicts))
    if any("landmark_mean" in r for r in rows):
        print(f"key landmarks (eye corners, mouth corners, nose tip): mean error of the proposal's "
              f"{np.mean([r['landmark_mean'] for r in rows]):.2f} mm (target <= 2), of MediaPipe's points as detected "
              f"{np.mean([r['raw_landmark_mean'] for r in rows]):.2f} mm; detect + annotate "
              f"{np.mean([r['detect_time'] for r in rows]):.2f} s per scan, detect + annotate + fit "
              f"{np.mean([r['detect_time'] + r['time'] for r in rows]):.2f} s (target <= 15)")
    compared = [r for r in rows if "t_time" in r]
    if compared:
        ours = np.mean([r["time"] for r in compared])
        theirs = np.mean([r["t_time"] for r in compared])
        print(f"on the {len(compared)} scans both ran: Omote {ours:.2f} s, mean error "
              f"{np.mean([r['mean'] for r in compared]):.2f} mm (p95 {np.mean([r['p95'] for r in compared]):.2f}); "
              f"trimesh nricp_amberg {theirs:.2f} s, mean error {np.mean([r['t_mean'] for r in compared]):.2f} mm "
              f"(p95 {np.mean([r['t_p95'] for r in compared]):.2f}); speed ratio {theirs / ours:.1f}x")


def ict_scans(count, prior_subjects):
    """(template, scans, prior): `count` simulated scans of ICT-FaceKit faces, each of its own subject (posture
    cycling), and a shape prior from `prior_subjects` other ICT subjects (None when 0): held out."""
    from core.assist import shape_prior_from_database
    from core.synth.ict import import_ict_database

    folder = Path(os.environ.get("OMOTE_ICT_DIR", Path(__file__).resolve().parents[2] / "shared" / "data"
                                 / "ict-facekit"))
    if not folder.is_dir():
        print(f"\nICT: {folder} is absent, skipped")
        return None, [], None
    database = import_ict_database(folder, subjects=prior_subjects + count, seed=0)
    template = database.template
    subjects = list(dict.fromkeys(database.subjects))
    scanned = subjects[prior_subjects:]
    scans = []
    for seed, subject in enumerate(scanned, start=1):
        posture = generate.POSTURES[seed % len(generate.POSTURES)]
        vertices = np.asarray(database.shape(subject, posture), dtype=np.float64)
        scans.append((seed, posture, synthesize_scan(vertices, template, seed=seed, unit=("mm", "cm", "m")[seed % 3])))
    prior = shape_prior_from_database(database, exclude_subjects=scanned) if prior_subjects else None
    if prior is not None:
        print(f"ICT shape prior: {prior_subjects} ICT subjects x 9 postures, {prior.model.n_components} components; "
              f"HELD OUT: the {count} scanned subjects are not in it")
    return template, scans, prior


def main() -> None:
    from core.template import load_template

    parser = argparse.ArgumentParser()
    parser.add_argument("--scans", type=int, default=20)
    parser.add_argument("--trimesh", type=int, default=2, help="how many of the scans also go through trimesh")
    parser.add_argument("--ict", type=int, default=0, help="how many ICT-FaceKit scans to fit as well (each of "
                                                           "its own subject)")
    parser.add_argument("--ict-prior-subjects", type=int, default=60, help="ICT subjects in the ICT shape prior "
                                                                           "(other than the scanned ones)")
    parser.add_argument("--model", default="both", help="shape prior: both (default), auto, none, or a database "
                                                        "folder (it must not hold the scanned subjects)")
    parser.add_argument("--annotator", choices=("perfect", "detected", "five"), default="perfect",
                        help="perfect: the truth landmarks and lines (default); detected: zero clicks (MediaPipe "
                             "detection and the proposal, unreviewed); five: the five primary truth landmarks given, "
                             "the detection filling the rest")
    parser.add_argument("--first-seed", type=int, default=1,
                        help="the scans' seeds are FIRST..FIRST+SCANS-1 (the zero-click figures use 201: seeds no "
                             "test uses)")
    parser.add_argument("--prior-max-residual", type=float,
                        help="FitOptions.prior_max_residual_mm for these fits (default: the fit's own)")
    args = parser.parse_args()
    if args.prior_max_residual is not None:
        FIT_OVERRIDES["prior_max_residual_mm"] = args.prior_max_residual
    template = load_template()
    prior = None
    if args.model != "none":
        from core.progress import run

        if args.model in ("both", "auto"):
            from core.assist import default_shape_prior_job

            prior = run(default_shape_prior_job(template))
            source = "the demo database (seed 0, subjects from default_rng([0, k]))"
        else:
            from core.assist import shape_prior_from_database
            from core.database import FaceDatabase

            prior = shape_prior_from_database(FaceDatabase.load(args.model))
            source = f"database {args.model}"
        if prior is None:
            print("shape prior: none available (the demo database is not in the user cache)")
        else:
            print(f"shape prior: {prior.source} -- {source}, {prior.model.n_components} components; HELD OUT: the "
                  f"scanned subjects are drawn from default_rng(seed), seed {args.first_seed}.."
                  f"{args.first_seed + args.scans - 1}, none is in the prior")
    else:
        print("shape prior: none")
    print(f"load: {os.getloadavg()[0]:.1f} (1 min average) on {os.cpu_count()} cores")
    print(f"annotator: {args.annotator}")
    scans = [(seed, *make_scan(template, seed)) for seed in range(args.first_seed, args.first_seed + args.scans)]
    print(f"default template: {template.n_vertices} vertices")
    runs = [None] if prior is None else [None, prior] if args.model == "both" else [prior]
    for model in runs:
        print(f"\n== {'without a shape prior' if model is None else 'with the shape prior'} ==")
        fit_scans(template, scans, args.trimesh if model is runs[-1] else 0, model, args.annotator)
    if args.ict:
        ict_template, ict, ict_prior = ict_scans(args.ict, 0 if args.model == "none" else args.ict_prior_subjects)
        if ict:
            print(f"\nICT-FaceKit faces, template {ict_template.name!r}: {ict_template.n_vertices} vertices")
            ict_runs = [None] if ict_prior is None else [None, ict_prior] if args.model == "both" else [ict_prior]
            for model in ict_runs:
                print(f"\n== ICT, {'without a shape prior' if model is None else 'with the ICT shape prior'} ==")
                fit_scans(ict_template, ict, 0, model, args.annotator)


if __name__ == "__main__":
    main()
