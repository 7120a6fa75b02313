"""How far to trust each landmark and feature line of a zero-click annotation: the measurement behind
:data:`core.assist.DETECTED_CONFIDENCE`.

For simulated raw scans of held-out subjects (benchmarks/fitting.py's ``make_scan``: all nine postures, units mm /
cm / m; seeds 301.. by default, which neither the tests nor the zero-click figures of benchmarks/fitting.py use),
``omote annotate``'s path runs unreviewed (MediaPipe's detection, then the proposal, with the demo shape prior), and
each name's error against the scan's truth is measured the way the fit uses it:

* a landmark: the distance of the proposed point from the true one (mm);
* a feature line: the mean distance, over the template chain's vertices, of where the fit would send each vertex
  on the proposed curve (:func:`core.fitting.line_correspondence`, with the proposed landmarks on the line as
  anchors, from the true chain) from the true vertex (mm): the correspondence error, not just the distance of the
  curve from the true line.

The confidence of a name is ``min(1, REFERENCE_MM / error)``, the error its median over the scans (one scan whose
face is found wrongly would otherwise set every name's weight; a left / right pair takes the mean of its two): 1 for a name detected about as well as a careful
hand annotation places it, less for one MediaPipe places worse (a fit weighs it by the square: an error twice as
large counts a quarter as much).

    python benchmarks/detection_confidence.py [--scans 20] [--first-seed 301]

Prints each scan's mean errors, then per name the mean error, its spread over the scans and the confidence, and the
table as a Python literal (paste it into core/assist.py when the detection or the proposal changes).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from fitting import make_scan, user_annotation  # noqa: E402

from core.fitting import line_correspondence  # noqa: E402
from core.synth.scan import UNIT_SCALE  # noqa: E402

REFERENCE_MM = 2.0  # the accuracy the zero-click issue asks of detected landmarks: trusted as placed by hand


def annotation_errors(template, scan, landmarks: dict, lines: dict) -> dict[str, float]:
    """name -> error (mm) of one unreviewed annotation against the scan's truth (see the module docstring)."""
    scale = UNIT_SCALE[scan.unit]
    errors = {name: float(np.linalg.norm(point - scan.landmarks[name]) / scale)
              for name, point in landmarks.items() if name in scan.landmarks}
    for name, curve in lines.items():
        spec = template.feature_lines[name]
        chain = spec.vertex_array()
        truth = scan.truth_vertices[chain]
        position = {int(v): i for i, v in enumerate(chain)}
        anchors = [(position[template.landmarks[n]], p) for n, p in landmarks.items()
                   if template.landmarks[n] in position]
        targets = line_correspondence(truth, np.asarray(curve, dtype=np.float64), spec.closed, anchors)
        errors[name] = float(np.linalg.norm(targets - truth, axis=1).mean() / scale)
    return errors


def main() -> None:
    from core.assist import default_shape_prior_job
    from core.progress import run
    from core.template import load_template

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=301)
    args = parser.parse_args()
    template = load_template()
    prior = run(default_shape_prior_job(template))
    print(f"shape prior: {'none (the demo database is not cached)' if prior is None else prior.source}")
    per_name: dict[str, list[float]] = {}
    start = time.perf_counter()
    for seed in range(args.first_seed, args.first_seed + args.scans):
        posture, scan = make_scan(template, seed)
        try:
            landmarks, lines, *_ = user_annotation(scan, template, "detected", prior)
        except Exception as error:  # noqa: BLE001 - a scan the detection cannot read is reported, not measured
            print(f"{seed:4d} {posture:12} FAILED: {error}", flush=True)
            continue
        errors = annotation_errors(template, scan, landmarks, lines)
        for name, value in errors.items():
            per_name.setdefault(name, []).append(value)
        print(f"{seed:4d} {posture:12} {scan.unit:3} landmarks {np.mean([errors[n] for n in landmarks]):5.2f} mm, "
              f"lines {np.mean([errors[n] for n in lines]):5.2f} mm", flush=True)
    print(f"\n{len(next(iter(per_name.values()), []))} scans in {time.perf_counter() - start:.0f} s; "
          f"confidence = min(1, {REFERENCE_MM:g} mm / median error)")
    print(f"{'name':20} {'median mm':>9} {'mean mm':>8} {'max mm':>7} {'confidence':>10}")
    table = {}
    medians = {name: float(np.median(values)) for name, values in per_name.items()}
    for name in sorted(per_name, key=lambda n: (n not in template.landmarks, n)):
        values = np.asarray(per_name[name])
        # a left / right pair shares one confidence (their mean median): a fit weighing one side's eye or mouth
        # corner more than the other's would pull the face sideways
        pair = [n for n in {name, name.replace("_left", "_right"), name.replace("_right", "_left")} if n in medians]
        table[name] = round(float(min(1.0, REFERENCE_MM / np.mean([medians[n] for n in pair]))), 2)
        print(f"{name:20} {medians[name]:9.2f} {values.mean():8.2f} {values.max():7.2f} {table[name]:10.2f}")
    print("\nDETECTED_CONFIDENCE = {" + ", ".join(f'"{n}": {v:g}' for n, v in table.items()) + "}")


if __name__ == "__main__":
    main()
