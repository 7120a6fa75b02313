"""A small batch folder in the layout ``omote batch`` writes, made from core APIs in well under a second (no cleanup,
no fit): for the review queue's tests (tests/core/test_batch_review.py, tests/gui/test_review_panel.py).

Each done item's "fit" is the default template itself (template frame) and its "scan" that template moved by a
rigid transform into a scan frame, with a bump of `bump_mm` on the nose tip region, so its residuals are zero but
for the bump. The report holds the transform (``scan_to_template``) and a QA verdict with reasons.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np

from core.batch import read_status
from core.io import write_mesh
from core.mesh import Mesh
from core.template import load_template

ITEMS = (("s0", "neutral", "done", "pass", []),
         ("s1", "neutral", "done", "check", ["surface distance p95 1.20 mm above 1.00 mm"]),
         ("s2", "neutral", "failed", None, []))


def scan_transform(seed: int) -> np.ndarray:
    """(4, 4) a rotation about y by 10 + 5 * seed degrees and a shift: template frame -> scan frame."""
    angle = np.radians(10.0 + 5.0 * seed)
    transform = np.eye(4)
    transform[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    transform[:3, 3] = [5.0 * seed, -20.0, 300.0]
    return transform


def make_batch_folder(out: Path, items=ITEMS, bump_mm: float = 2.0, to_scan=scan_transform) -> Path:
    """Write a batch folder at `out` holding `items` (subject, posture, state, verdict, QA reasons); item k's scan
    is in the pose `to_scan(k)` ((4, 4), template frame -> scan frame)."""
    template = load_template("default")
    out.mkdir(parents=True, exist_ok=True)
    read_status(out)  # creates batch.sqlite with omote batch's items table
    with sqlite3.connect(out / "batch.sqlite") as table:
        for seed, (subject, posture, state, verdict, reasons) in enumerate(items):
            folder = out / "items" / subject / posture
            error = None
            if state == "done":
                folder.mkdir(parents=True, exist_ok=True)
                scan_pose = to_scan(seed)
                vertices = np.array(template.vertices, dtype=np.float64)
                nose = np.argmax(vertices[:, 2])
                near = np.linalg.norm(vertices - vertices[nose], axis=1) < 8.0
                scan_vertices = vertices.copy()
                scan_vertices[near, 2] += bump_mm
                scan_vertices = scan_vertices @ scan_pose[:3, :3].T + scan_pose[:3, 3]
                write_mesh(folder / "cleaned.ply", Mesh(scan_vertices, template.faces))
                write_mesh(folder / "fit.ply", Mesh(vertices, template.faces))
                qa = {"verdict": verdict, "reasons": list(reasons), "flipped_triangles": seed,
                      "degenerate_triangles": 0, "thresholds": {"surface_distance_p95_mm": 1.0}}
                report = {"subject": subject, "posture": posture, "qa": qa, "surface_distance_mean_mm": 0.1 * seed,
                          "scan_to_template": np.linalg.inv(scan_pose).tolist()}
                (folder / "report.json").write_text(json.dumps(report), encoding="utf-8")
            else:
                error = f"{subject}.ply: not a PLY file"
            table.execute("INSERT OR REPLACE INTO items (subject, posture, state, verdict, distance_mean_mm, "
                          "flipped_triangles, seconds, error, input_sha256, parameters_sha256, file, finished) "
                          "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                          (subject, posture, state, verdict, 0.1 * seed if state == "done" else None,
                           seed if state == "done" else None, 1.0, error, "0" * 64, "1" * 64, f"{subject}.ply", 0.0))
    return out
