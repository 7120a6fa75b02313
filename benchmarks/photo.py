"""Photograph -> neutral face (core.photo) on faces whose 3D truth is known, against the no-fit baseline.

Held-out generated faces (another seed than the model's database) are rendered off-screen with skin-like shading
(core.photo.render_photo: VTK, 640 x 640) at yaw 0 and +/-20 degrees and two focal lengths (vertical fields of view
20 and 45 degrees); photo_job fits the neutral model (PCA of the database's neutrals) with the default focal
length start (no EXIF). The fitted neutral is compared with the truth after a similarity alignment (Procrustes
with scale) over the template's face region: mean and p95 per-vertex error, against the model's mean face (the
no-fit baseline) aligned the same way; the ratio is fit / mean face. Time per photograph: detection + fit +
texture (the model's one-off calibration detection is timed apart).

Targets (issue 18): frontal held-out generated faces <= 2.0 mm mean; at least 40% better than the mean face at
every pose; under 5 s per photograph.

    python benchmarks/photo.py [--subjects 60] [--faces 6] [--components 30] [--ict ../shared/data/ict-facekit]
    python benchmarks/photo.py --no-shading   # the landmark fit alone (photo_job(shading=False))
    python benchmarks/photo.py --subjects 187 --detector-errors 40   # where MediaPipe's error comes from

The last column, "landmarks only", is the same photographs' landmark fit before the shading refinement
(PhotoFit.landmark_coefficients; its error and, in brackets, how much better than the mean face it is).

--detector-errors N renders the first N subjects of the model's own database (training faces, never the held-out
seed) at each yaw (vertical field of view 30 degrees) and compares MediaPipe's points with the true projections of
the calibrated points (after the best 2D similarity, which a camera fit absorbs), per group of points: root mean
square, the part shared by every face (bias: what the calibration's learned displacement removes) and the rest
(noise).

Measured (2 cores shared with other sessions; --subjects 187 --faces 6 --ict), with the shading refinement
(core.photo.refine_with_shading, its settings chosen on seed-2 faces, never on this seed 1): the accuracy targets
are met on these renders. Generated faces: fitted 1.23-1.40 mm mean (frontal 1.27-1.28) against the mean face's
2.70, 48-54% better; the landmark fit alone, in the same run, 2.48-2.63 (3-8% better; before MediaPipe's
displacements were learned 2.60-2.91). ICT identities: 1.77-1.92 against 3.23 (41-45% better; the landmarks
alone 2.48-2.80, 13-23%). Time per photograph on a quiet machine (the same command, nothing else running, same
errors): generated 1.3-2.1 s, ICT 1.1-1.4 s. Under load (other sessions) the landmark fit before the refinement
took up to 20 s (scipy's least_squares with threaded BLAS calls; the refinement avoids them, core.photo._combine).
Why the landmarks alone fall short (--detector-errors 40, frontal): MediaPipe's eye, nose and lip points on these
renders are 6.8 px (rms) from the true projections after the best 2D similarity, 5.9 px of it the same on every
face (learned, see core.photo) and 3.4 px not (3.5-3.8 on the brows, 7-8 on the outline; noise that no linear
function of the true shape predicts on held-out training faces); the true faces' 2D displacement from the mean
face at those points is only 1.6-4.5 px. Fitted to the exact projections instead (an oracle), the landmark fit
gives 1.0-1.4 mm. The shading carries what the points lack; but these renders are what the shading model
assumes (one uniform skin colour, a headlight, no shadows): on the same seed-2 faces painted with dark brows,
lashes, red lips and blotches the refinement took 2.79 mm to 2.26 (core.photo's docstring). On a photograph of
a real textured face it does not help: --real-scan ../shared/data/scans/fran_cut.vtk (a scan with its own texture,
smiling, cut at the cheeks; --subjects 187) gives, after the similarity ICP, the landmark fit 4.22 mm mean (p95
8.46, 89% of the face region within 10 mm of the scan) and the refined one 4.40 mm (p95 8.72, 87%). Real
photographs (hair, specularity, cast shadows, an unknown camera response) are not measured.

    python benchmarks/photo.py --subjects 187 --faces 1 --real-scan ../shared/data/scans/fran_cut.vtk
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from core.alignment import apply_similarity, similarity_transform
from core.mesh import Mesh
from core.photo import correspondence, neutral_model, photo_job, render_photo
from core.progress import run
from core.synth.generate import generate_database

YAWS = (0.0, 20.0, -20.0)
VIEW_ANGLES = (20.0, 45.0)


def face_errors(fitted: np.ndarray, truth: np.ndarray, face: np.ndarray) -> np.ndarray:
    scale, rotation, translation = similarity_transform(fitted[face], truth[face])
    return np.linalg.norm(apply_similarity(fitted[face], scale, rotation, translation) - truth[face], axis=1)


def measure(database, held_out, components: int, label: str, shading: bool = True) -> None:
    """Fit every held-out neutral at every pose and focal length; print the table against the mean face (and,
    with the shading refinement on, the landmark fit it started from)."""
    template = database.template
    face = template.region("face")
    model, _ = neutral_model(database, components)
    clock = time.perf_counter()
    correspondence(model, template)  # the one-off calibration (mean face + learned displacements; cached)
    calibration = time.perf_counter() - clock
    mean_face = model.mean.reshape(-1, 3)
    rows = {}
    for subject in held_out.subject_ids:
        truth = held_out.shape(subject)
        baseline = face_errors(mean_face, truth, face)
        for view_angle in VIEW_ANGLES:
            for yaw in YAWS:
                image, _ = render_photo(Mesh(truth, template.faces), yaw, view_angle)
                clock = time.perf_counter()
                try:
                    fit = run(photo_job(image, (model, template), n_components=None, shading=shading))
                except Exception as error:  # noqa: BLE001 - a failed photograph is a row of the table
                    rows.setdefault((yaw, view_angle), []).append((None, baseline, time.perf_counter() - clock,
                                                                   None))
                    print(f"{subject} yaw {yaw:+.0f} fov {view_angle:.0f}: {error}")
                    continue
                seconds = time.perf_counter() - clock
                landmarks = (None if fit.landmark_coefficients is None else
                             face_errors(model.instance(fit.landmark_coefficients), truth, face))
                rows.setdefault((yaw, view_angle), []).append((face_errors(fit.neutral, truth, face), baseline,
                                                               seconds, landmarks))
    print(f"\n{label}: {model.n_components} components; {len(held_out.subject_ids)} held-out faces; calibration "
          f"{calibration:.1f} s (once per model, then from the user cache)")
    print(f"{'yaw':>5} {'fov':>4} {'fitted':>6} | {'fit mean':>8} {'fit p95':>8} | {'mean-face':>9} {'p95':>6} | "
          f"{'ratio':>5} {'better':>6} | {'s/photo':>7} | {'landmarks only':>14}")
    pooled = []
    for (yaw, view_angle), entries in sorted(rows.items(), key=lambda item: (item[0][1], abs(item[0][0]), item[0][0])):
        fitted = [e for e in entries if e[0] is not None]
        fit_mean = np.mean([e[0].mean() for e in fitted]) if fitted else np.nan
        fit_p95 = np.mean([np.percentile(e[0], 95) for e in fitted]) if fitted else np.nan
        base_mean = np.mean([e[1].mean() for e in fitted]) if fitted else np.nan
        base_p95 = np.mean([np.percentile(e[1], 95) for e in fitted]) if fitted else np.nan
        seconds = np.mean([e[2] for e in entries])
        ratio = fit_mean / base_mean
        pooled.append((yaw, fit_mean, base_mean, seconds))
        landmarks = [e[3].mean() for e in fitted if e[3] is not None]
        before = f"{np.mean(landmarks):8.2f} ({100 * (1 - np.mean(landmarks) / base_mean):3.0f}%)" if landmarks else ""
        print(f"{yaw:+5.0f} {view_angle:4.0f} {len(fitted):>3}/{len(entries):<2} | {fit_mean:8.2f} {fit_p95:8.2f} | "
              f"{base_mean:9.2f} {base_p95:6.2f} | {ratio:5.2f} {100 * (1 - ratio):5.0f}% | {seconds:7.2f} | {before}")
    frontal = [p for p in pooled if p[0] == 0.0]
    print(f"targets: frontal mean {np.mean([p[1] for p in frontal]):.2f} mm (<= 2.0); worst pose "
          f"{100 * (1 - max(p[1] / p[2] for p in pooled)):.0f}% better than the mean face (>= 40%); "
          f"{max(p[3] for p in pooled):.2f} s per photograph at most (< 5)")


def detector_errors(database, n_faces: int, components: int) -> None:
    """Print MediaPipe's error on rendered training faces: rms, shared bias and noise per group of points, per yaw."""
    from core.landmarks import FaceLandmarker
    from core.photo import render_photo_view, view_camera

    template = database.template
    model, _ = neutral_model(database, components)
    corr = correspondence(model, template)
    groups = {"brows": [n.startswith("brow") for n in corr.names], "outline": [n == "jaw" for n in corr.names]}
    groups["eyes, nose, lips"] = [not (a or b) for a, b in zip(groups["brows"], groups["outline"])]
    errors = {yaw: [] for yaw in YAWS}
    with FaceLandmarker(num_faces=1) as landmarker:
        for subject in database.subject_ids[:n_faces]:
            truth = database.shape(subject)
            for yaw in YAWS:
                view = render_photo_view(Mesh(truth, template.faces), yaw, 30.0)
                faces = landmarker.detect(view.image)
                if not faces:
                    continue
                projected = view_camera(view).project(corr.points(truth))
                detected = faces[0][corr.ids, :2]
                errors[yaw].append(detected - _similar(projected, detected))
    print(f"\nMediaPipe on {n_faces} rendered training faces (fov 30), px after the best 2D similarity")
    print(f"{'yaw':>5} {'points':>17} | {'rms':>5} {'bias':>5} {'noise':>5}")
    for yaw, entries in errors.items():
        stack = np.array(entries)  # (faces, p, 2)
        bias = stack.mean(axis=0)
        for group, mask in groups.items():
            mask = np.array(mask)
            rms = np.sqrt((stack[:, mask] ** 2).sum(-1).mean())
            shared = np.sqrt((bias[mask] ** 2).sum(-1).mean())
            noise = np.sqrt(((stack[:, mask] - bias[mask]) ** 2).sum(-1).mean())
            print(f"{yaw:+5.0f} {group:>17} | {rms:5.2f} {shared:5.2f} {noise:5.2f}")


def _similar(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """`source` (n, 2) moved by the 2D similarity that best meets `target`."""
    a, b = source - source.mean(axis=0), target - target.mean(axis=0)
    za, zb = a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1]
    moved = (np.conj(za) @ zb) / (np.conj(za) @ za) * za
    return np.stack([moved.real, moved.imag], axis=1) + target.mean(axis=0)


def real_scan(path: str, database, components: int) -> None:
    """A photograph of a real textured face: the scan at `path` rendered from the front with its own texture (VTK,
    as core.landmarks renders a scan; its face found by core.facing), fitted with and without the shading
    refinement. No correspondence is known: the fitted face region is aligned to the scan by a similarity ICP
    (closest scan vertices, the nearest 70% or those within 10 mm), and its distance to the nearest scan vertex is
    reported over the vertices within 10 mm (the scan is cut: the rest lies beyond its edge)."""
    from scipy.spatial import cKDTree

    from core.facing import face_view
    from core.io import read_scan_in_mm
    from core.landmarks import VIEW_SIZE, ScanRenderer

    mesh, _, _ = read_scan_in_mm(path)
    view_angle = 20.0
    framing = face_view(mesh)
    distance = 0.5 * framing.size / 0.7 / np.tan(np.radians(view_angle) / 2)
    renderer = ScanRenderer(mesh)
    try:
        view = renderer.render(framing.centre + distance * framing.toward, framing.centre, framing.up, view_angle)
    finally:
        renderer.close()
    focal = VIEW_SIZE / 2 / np.tan(np.radians(view_angle) / 2)
    scan_points = np.asarray(mesh.vertices, dtype=np.float64)
    tree = cKDTree(scan_points)
    face = database.template.region("face")
    towards_camera = np.stack([np.cross(framing.up, framing.toward), framing.up, framing.toward], axis=1)
    print(f"\na real textured face: {path} rendered from the front ({'textured' if mesh.texture is not None else 'grey'}),"
          f" the model of the generated faces' table ({components} components)")
    for shading in (False, True):
        started = time.perf_counter()
        fit = run(photo_job(view.image, database, focal_px=focal, n_components=components, shading=shading))
        seconds = time.perf_counter() - started
        points = np.asarray(fit.neutral, dtype=np.float64)[face]
        aligned = (points - points.mean(axis=0)) @ towards_camera.T + framing.centre
        for _ in range(40):
            gap, nearest = tree.query(aligned)
            kept = gap < max(10.0, float(np.quantile(gap, 0.7)))
            scale, rotation, translation = similarity_transform(points[kept], scan_points[nearest[kept]])
            aligned = apply_similarity(points, scale, rotation, translation)
        gap, _ = tree.query(aligned)
        near = gap < 10.0
        print(f"  {'shading-refined' if shading else 'landmarks only'}: {near.mean():.0%} of the face region within "
              f"10 mm of the scan, mean {gap[near].mean():.2f} mm, p95 {np.quantile(gap[near], 0.95):.2f} mm; "
              f"{seconds:.1f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", type=int, default=60,
                        help="subjects of the model's database (seed 0; 187 is the demo database)")
    parser.add_argument("--faces", type=int, default=6, help="held-out faces (seed 1)")
    parser.add_argument("--components", type=int, default=30)
    parser.add_argument("--ict", metavar="DIR", help="also ICT-FaceKit identities (prior: 40 of seed 0, held-out "
                                                     "--faces of seed 1), e.g. ../shared/data/ict-facekit")
    parser.add_argument("--real-scan", metavar="SCAN",
                        help="also a photograph of a real textured face: this scan rendered from the front, e.g. "
                             "../shared/data/scans/fran_cut.vtk")
    parser.add_argument("--no-shading", action="store_true",
                        help="the landmark fit alone (photo_job(shading=False))")
    parser.add_argument("--detector-errors", type=int, metavar="N",
                        help="instead: MediaPipe's error on N rendered training faces (bias and noise)")
    args = parser.parse_args()

    database = generate_database(args.subjects, seed=0, postures=("neutral",))
    if args.detector_errors:
        detector_errors(database, args.detector_errors, args.components)
        return
    held_out = generate_database(args.faces, seed=1, postures=("neutral",))
    measure(database, held_out, args.components, f"generated faces: model of {args.subjects} subjects (seed 0)",
            not args.no_shading)
    if args.ict:
        from core.synth.ict import import_ict_database

        prior = import_ict_database(args.ict, 40, seed=0)
        held_out = import_ict_database(args.ict, args.faces, seed=1)
        measure(prior, held_out, args.components, "ICT-FaceKit identities: prior of 40 ICT identities (seed 0)",
                not args.no_shading)
    if args.real_scan:
        real_scan(args.real_scan, database, args.components)


if __name__ == "__main__":
    main()
