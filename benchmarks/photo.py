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

Measured (2 shared cores, --subjects 187 --faces 6 --ict): the targets are NOT met. Generated faces: fitted
2.6-2.9 mm mean against the mean face's 2.70 (-8% to +4%); with a 60-subject model 2.5-2.7 against 2.82 (4-12%).
ICT identities: 3.4 mm frontal against 3.2, 4.1-4.2 at +/-20 degrees. 0.5-1.7 s per photograph. Why: with the
true camera, the true faces' 2D displacement from the mean face at the points used is 1.6-4.5 px, and MediaPipe's
error on these renders is about 4 px; fitted to the exact projections instead (an oracle), the same fit gives
1.0-1.4 mm.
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


def measure(database, held_out, components: int, label: str) -> None:
    """Fit every held-out neutral at every pose and focal length; print the table against the mean face."""
    template = database.template
    face = template.region("face")
    model, _ = neutral_model(database, components)
    clock = time.perf_counter()
    correspondence(model, template)  # the one-off calibration on the model's mean face (cached)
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
                    fit = run(photo_job(image, (model, template), n_components=None))
                except Exception as error:  # noqa: BLE001 - a failed photograph is a row of the table
                    rows.setdefault((yaw, view_angle), []).append((None, baseline, time.perf_counter() - clock))
                    print(f"{subject} yaw {yaw:+.0f} fov {view_angle:.0f}: {error}")
                    continue
                seconds = time.perf_counter() - clock
                rows.setdefault((yaw, view_angle), []).append((face_errors(fit.neutral, truth, face), baseline,
                                                               seconds))
    print(f"\n{label}: {model.n_components} components; {len(held_out.subject_ids)} held-out faces; calibration "
          f"on the mean face {calibration:.1f} s (once per model)")
    print(f"{'yaw':>5} {'fov':>4} {'fitted':>6} | {'fit mean':>8} {'fit p95':>8} | {'mean-face':>9} {'p95':>6} | "
          f"{'ratio':>5} {'better':>6} | {'s/photo':>7}")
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
        print(f"{yaw:+5.0f} {view_angle:4.0f} {len(fitted):>3}/{len(entries):<2} | {fit_mean:8.2f} {fit_p95:8.2f} | "
              f"{base_mean:9.2f} {base_p95:6.2f} | {ratio:5.2f} {100 * (1 - ratio):5.0f}% | {seconds:7.2f}")
    frontal = [p for p in pooled if p[0] == 0.0]
    print(f"targets: frontal mean {np.mean([p[1] for p in frontal]):.2f} mm (<= 2.0); worst pose "
          f"{100 * (1 - max(p[1] / p[2] for p in pooled)):.0f}% better than the mean face (>= 40%); "
          f"{max(p[3] for p in pooled):.2f} s per photograph at most (< 5)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", type=int, default=60,
                        help="subjects of the model's database (seed 0; 187 is the demo database)")
    parser.add_argument("--faces", type=int, default=6, help="held-out faces (seed 1)")
    parser.add_argument("--components", type=int, default=30)
    parser.add_argument("--ict", metavar="DIR", help="also ICT-FaceKit identities (prior: 40 of seed 0, held-out "
                                                     "--faces of seed 1), e.g. ../shared/data/ict-facekit")
    args = parser.parse_args()

    database = generate_database(args.subjects, seed=0, postures=("neutral",))
    held_out = generate_database(args.faces, seed=1, postures=("neutral",))
    measure(database, held_out, args.components, f"generated faces: model of {args.subjects} subjects (seed 0)")
    if args.ict:
        from core.synth.ict import import_ict_database

        prior = import_ict_database(args.ict, 40, seed=0)
        held_out = import_ict_database(args.ict, args.faces, seed=1)
        measure(prior, held_out, args.components, "ICT-FaceKit identities: prior of 40 ICT identities (seed 0)")


if __name__ == "__main__":
    main()
