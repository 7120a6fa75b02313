"""The mouth's corners from the scan's relief (core.commissure): the fissure walk on height fields made here, and
the corners on simulated scans against their truth and against MediaPipe's."""

from __future__ import annotations

import numpy as np
import pytest

from core.commissure import fissure_mask, start_run, walk

PIXEL_MM = 0.2
ROWS, COLUMNS = 200, 600
MIDDLE_ROW = 100


def lips(valley_mm: float = 2.0, half_length: int = 150, opening_half_length: int = 0,
         opening_rows: float = 0.0) -> np.ndarray:
    """A height field (mm) of two lips meeting along row 100: a valley `valley_mm` deep at column 300 that fades
    linearly to nothing `half_length` columns to either side, over a gently sloping face; optionally an opening
    (NaN) `opening_rows` high at the middle, narrowing to its ends `opening_half_length` columns out."""
    rows, columns = np.mgrid[0:ROWS, 0:COLUMNS].astype(float)
    face = 0.002 * (columns - 300) + 0.001 * rows
    fade = np.clip(1.0 - np.abs(columns - 300) / half_length, 0.0, None)
    height = face - valley_mm * fade * np.exp(-((rows - MIDDLE_ROW) * PIXEL_MM / 0.8) ** 2)
    if opening_half_length:
        half_height = opening_rows / 2.0 * np.clip(1.0 - np.abs(columns - 300) / opening_half_length, 0.0, None)
        height[np.abs(rows - MIDDLE_ROW) < half_height] = np.nan
    return height


def walk_both_ways(height: np.ndarray, row_tolerance: float = 2.0) -> tuple[int, int]:
    """The columns where the walk from the middle ends to the right and to the left (its rows near the lips')."""
    mask = fissure_mask(height, PIXEL_MM)
    holes = np.isnan(height)
    start = start_run(mask, holes, 300, MIDDLE_ROW, 20)
    assert start is not None
    (right, right_row), (left, left_row) = (walk(mask, holes, height, start, step) for step in (-1, 1))
    assert abs(right_row - MIDDLE_ROW) <= row_tolerance and abs(left_row - MIDDLE_ROW) <= row_tolerance
    return right, left


def test_the_walk_ends_where_the_lips_valley_fades():
    """The valley is deeper than the 0.5 mm a fissure needs out to 3/4 of its half length (its depth there is 0.5 mm
    of 2): the walk ends there, on both sides."""
    right, left = walk_both_ways(lips())
    assert abs(right - (300 - 112)) <= 4 and abs(left - (300 + 112)) <= 4


def test_the_walk_goes_from_an_opening_on_along_the_closed_fissure():
    """An open mouth: the walk starts in the opening and follows the fissure past the opening's ends, where the lips
    still meet, to where it fades."""
    right, left = walk_both_ways(lips(opening_half_length=80, opening_rows=30))
    assert abs(right - (300 - 112)) <= 4 and abs(left - (300 + 112)) <= 4


def test_a_dropout_joined_to_the_opening_is_not_followed():
    """A scan's dropout (a round hole) overlapping the opening's narrowing end: the opening grows again there and the
    walk stops at its narrowest; without the dropout it goes on to the fissure's end."""
    height = lips(opening_half_length=100, opening_rows=30)
    rows, columns = np.mgrid[0:ROWS, 0:COLUMNS]
    height[(rows - MIDDLE_ROW - 12) ** 2 + (columns - 400) ** 2 < 20 ** 2] = np.nan
    right, left = walk_both_ways(height)
    assert abs(right - (300 - 112)) <= 4
    assert 380 - 15 < left < 385  # stopped where the dropout begins (column 380), not inside it or beyond


def test_a_fold_running_off_steeply_is_not_followed():
    """A valley that turns away from the lips, 3 rows per column (a fold): the walk notices the turn within the
    :data:`core.commissure.SLOPE_COLUMNS` columns it averages over and stops there."""
    height = lips(half_length=280)
    rows, columns = np.mgrid[0:ROWS, 0:COLUMNS].astype(float)
    fold_row = MIDDLE_ROW - 3.0 * (columns - 380)  # from column 380 the fold climbs 3 rows per column
    fold = (columns > 380) & (np.abs(rows - fold_row) < 3)
    height = np.where(columns > 380, lips(valley_mm=0.0, half_length=280), height)  # the lips' valley ends at 380
    height[fold] -= 2.0
    _, left = walk_both_ways(height, row_tolerance=10.0)
    assert 376 <= left <= 384


@pytest.mark.parametrize(("seed", "posture", "limit_mm"), [(113, "closed_smile", 1.5), (116, "open_smile", 1.0)])
def test_the_corners_of_a_smile_come_from_the_relief(seed, posture, limit_mm):
    """Simulated raw scans (benchmarks/fitting.py's recipe, seeds the benchmarks do not use): MediaPipe puts the
    corners of a smile inward and in front (measured 8.5 / 9.6 mm off on seed 113, 3.5 / 2.9 mm on 116); the
    relief puts them 0.8 / 0.8 and 0.4 / 0.2 mm from the truth, and the lines through them end there."""
    from core.landmarks import detect_landmarks
    from core.template import load_template
    from tests.core.test_landmarks import recipe_scan

    template = load_template()
    scan = recipe_scan(template, seed, posture)
    detection = detect_landmarks(scan.mesh)
    assert {"mouth_corner_right", "mouth_corner_left"} <= set(detection.relief)
    landmarks, lines = detection.landmarks(), detection.lines()
    for name, index in (("mouth_corner_right", 61), ("mouth_corner_left", 291)):
        error = np.linalg.norm(landmarks[name] - scan.landmarks[name])
        assert error < limit_mm < np.linalg.norm(detection.points[index] - scan.landmarks[name]), name
    assert np.array_equal(lines["upper_lip"][0], landmarks["mouth_corner_right"])
    assert np.array_equal(lines["lower_lip"][-1], landmarks["mouth_corner_left"])
    assert np.array_equal(lines["mouth"][0], landmarks["mouth_corner_right"])


def test_the_upper_lips_midpoint_is_its_edge_above_its_most_protruding_point():
    """A mouth's close-up seen straight on (a height field in mm, 0.1 mm pixels): the upper lip a bump 5 mm high
    at row 100 (a Gaussian 10 rows wide), the nose far higher above row 40. MediaPipe's point 0 at row 103 (low, as
    on shaded renders) and its inner lip at row 130: the midpoint is the first row above the bump's top where the
    lip has fallen no more than 0.5 mm (row 96), not the nose, which lies beyond the 6 mm searched."""
    from core.commissure import upper_lip_midpoint
    from core.landmarks import View

    size, distance = 200, 1000.0
    half_width_mm = 0.1 * size / 2.0  # 0.1 mm pixels at the lips
    angle = 2.0 * np.degrees(np.arctan(half_width_mm / distance))
    rows = np.arange(size, dtype=float)
    profile = 5.0 * np.exp(-((rows - 100.0) ** 2) / (2.0 * 10.0 ** 2))
    profile[rows < 40] = 20.0  # the nose
    height = np.repeat(profile[:, None], size, axis=1)
    view = View(np.zeros((size, size, 3), np.uint8), np.array([0.0, 0.0, distance]), np.zeros(3),
                np.array([0.0, 1.0, 0.0]), angle, None, distance - height)
    pixel_mm = view.pixel_size(distance)

    def at(column, row):  # a point on the plane z = 0 drawn at (column, row)
        return view.position + view.rays(np.array([[column, row]], float))[0] * distance

    points = np.zeros((478, 3))
    points[61], points[291], points[0], points[13] = at(60, 110), at(140, 110), at(100, 103), at(100, 130)
    midline = view.pixels_of(points[[61, 291]].mean(axis=0)[None])[0, 0]  # column 100
    found = upper_lip_midpoint(view, height, points, midline, pixel_mm)
    assert found is not None
    column, row = view.pixels_of(found[None])[0]
    assert abs(column - 100) < 0.6 and abs(row - 96) < 0.6, (column, row)
    assert abs(found[2] - profile[96]) < 0.05  # on the surface
