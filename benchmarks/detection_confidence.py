"""How far to trust each landmark and feature line of a zero-click annotation: the measurement behind
:data:`core.assist.DETECTED_CONFIDENCE`.

For simulated raw scans of held-out subjects (benchmarks/fitting.py's ``make_scan``: all nine postures, units mm /
cm / m; seeds 301.. by default, which neither the tests nor the zero-click figures of benchmarks/fitting.py use),
``omote annotate``'s path runs unreviewed (MediaPipe's detection, then the proposal, with the demo shape prior), and
each name's error against the scan's truth is measured the way the fit uses it:

* a landmark: the proposed point minus the true one (mm, in the detected face's frame);
* a feature line: where the fit would send each vertex of the template chain on the proposed curve
  (:func:`core.fitting.line_correspondence`, with the proposed landmarks on the line as anchors, from the true
  chain) minus the true vertex: the mean of its length is the line's error (the correspondence error, not just the
  distance of the curve from the true line), its mean the line's offset.

The confidence of a name is ``min(1, REFERENCE_MM / error)``, the error its median over the scans (one scan whose
face is found wrongly would otherwise set every name's weight): 1 for a name detected about as well as a careful
hand annotation places it, less for one placed worse (a fit weighs it by the square: an error twice as large
counts a quarter as much). A left / right pair shares one value. The median offset per name (x to the subject's
left, y up, z out) is printed too; it is not corrected for (core.assist.DETECTED_CONFIDENCE says why).

    python benchmarks/detection_confidence.py [--scans 20] [--first-seed 301]

Prints each scan's mean errors, then per name the median, mean and largest error, the confidence and the offset,
and the table as a Python literal (paste it into core/assist.py when the detection or the proposal changes).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from fitting import make_scan  # noqa: E402

from core.fitting import line_correspondence  # noqa: E402
from core.synth.scan import UNIT_SCALE  # noqa: E402

REFERENCE_MM = 2.0  # the accuracy the zero-click issue asks of detected landmarks: trusted as placed by hand


def annotation_errors(template, scan, detection, landmarks: dict, lines: dict) -> dict[str, np.ndarray]:
    """name -> signed error (3,) mm in the detected face's frame (x to the subject's left, y up, z out) of one
    unreviewed annotation against the scan's truth (see the module docstring); its norm is the error."""
    scale = UNIT_SCALE[scan.unit]
    frame = detection.frame
    errors = {name: frame @ (point - scan.landmarks[name]) / scale
              for name, point in landmarks.items() if name in scan.landmarks}
    for name, curve in lines.items():
        spec = template.feature_lines[name]
        chain = spec.vertex_array()
        truth = scan.truth_vertices[chain]
        position = {int(v): i for i, v in enumerate(chain)}
        anchors = [(position[template.landmarks[n]], p) for n, p in landmarks.items()
                   if template.landmarks[n] in position]
        targets = line_correspondence(truth, np.asarray(curve, dtype=np.float64), spec.closed, anchors)
        difference = (targets - truth) @ frame.T / scale
        errors[name] = np.append(difference.mean(axis=0), np.linalg.norm(difference, axis=1).mean())
    return errors


def _pair(name: str, names) -> list[str]:
    return [n for n in {name, name.replace("_left", "_right"), name.replace("_right", "_left")} if n in names]


def main() -> None:
    from core.annotation import curves
    from core.assist import default_shape_prior_job, propose_from_detection_job
    from core.landmarks import detect_landmarks
    from core.progress import run
    from core.template import load_template

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=301)
    args = parser.parse_args()
    template = load_template()
    prior = run(default_shape_prior_job(template))
    print(f"shape prior: {'none (the demo database is not cached)' if prior is None else prior.source}")
    per_name: dict[str, list[np.ndarray]] = {}
    start = time.perf_counter()
    for seed in range(args.first_seed, args.first_seed + args.scans):
        posture, scan = make_scan(template, seed)
        try:
            detection = detect_landmarks(scan.mesh)
            proposal = run(propose_from_detection_job(scan.mesh, template, detection, model=prior))
        except Exception as error:  # noqa: BLE001 - a scan the detection cannot read is reported, not measured
            print(f"{seed:4d} {posture:12} FAILED: {error}", flush=True)
            continue
        landmarks = {name: point.position for name, point in proposal.landmarks.items()}
        errors = annotation_errors(template, scan, detection, landmarks, curves(scan.mesh, proposal, template))
        for name, value in errors.items():
            per_name.setdefault(name, []).append(value)
        size = {name: (np.linalg.norm(v) if len(v) == 3 else v[3]) for name, v in errors.items()}
        print(f"{seed:4d} {posture:12} {scan.unit:3} landmarks "
              f"{np.mean([size[n] for n in landmarks]):5.2f} mm, lines "
              f"{np.mean([size[n] for n in size if n not in landmarks]):5.2f} mm", flush=True)
    count = len(next(iter(per_name.values()), []))
    print(f"\n{count} scans in {time.perf_counter() - start:.0f} s; confidence = min(1, {REFERENCE_MM:g} mm / "
          "median error); offset = median signed error (x, y, z) in the face's frame")
    print(f"{'name':20} {'median mm':>9} {'mean mm':>8} {'max mm':>7} {'confidence':>10}  offset (x, y, z) mm")
    confidence, offset = {}, {}
    sizes = {name: np.array([np.linalg.norm(v[:3]) if len(v) == 3 else v[3] for v in values])
             for name, values in per_name.items()}
    medians = {name: float(np.median(values)) for name, values in sizes.items()}
    mirror = np.array([-1.0, 1.0, 1.0])
    for name in sorted(per_name, key=lambda n: (n not in template.landmarks, n)):
        # a left / right pair shares one confidence (their mean median) and one offset (mirrored across x): a fit
        # weighing one side's eye or mouth corner more than the other's would pull the face sideways
        pair = _pair(name, medians)
        confidence[name] = round(float(min(1.0, REFERENCE_MM / np.mean([medians[n] for n in pair]))), 2)
        signed = [np.median(np.stack(per_name[n])[:, :3], axis=0) * (mirror if n != name else 1.0) for n in pair]
        offset[name] = np.round(np.mean(signed, axis=0), 1)
        print(f"{name:20} {medians[name]:9.2f} {sizes[name].mean():8.2f} {sizes[name].max():7.2f} "
              f"{confidence[name]:10.2f}  {offset[name].tolist()}")
    print("\nDETECTED_CONFIDENCE = {" + ", ".join(f'"{n}": {v:g}' for n, v in confidence.items() if v < 1) + "}")


if __name__ == "__main__":
    main()
