"""The mouth's corners (the commissures) from the scan's relief, where the lips' fissure ends; and the upper lip's
midpoint, its edge above its most protruding point (:func:`upper_lip_midpoint`).

MediaPipe places the mouth corners from the image alone; on shaded renders of untextured scans it puts them 3-5 mm
off on average (up to 17 mm on a smile: benchmarks/fitting.py's key landmarks), in front of the corners on spread
lips and outward or behind them on rounded ones. The scan's relief knows better: between the lips runs a fissure, a
valley in the surface (or the mouth's opening, a hole), and the commissure is where it ends. (On a textured render
MediaPipe sees the lips and the line between them, and core.landmarks keeps its corners.)

:func:`mouth_relief` renders the mouth from the front of the detected face (a narrow view angle, nearly
orthographic, about :data:`VIEW_WIDTHS` mouth widths across) and reads the depth buffer as a height field in mm;
:func:`commissures` finds the corners in it.
A column's *fissure* pixels are the ones that see no surface (the opening) or lie in a valley: more than
:data:`VALLEY_MM` below the highest point within :data:`VALLEY_REACH_MM` above them and below them. From the
fissure at the mouth's middle (the run of fissure pixels nearest MediaPipe's inner lips) the walk follows it
column by column to each side, from run to touching run, and stops where

- no fissure pixel touches the last run (the fissure has faded into the cheek: the corner);
- a valley turns steeply (more than :data:`MAX_SLOPE` pixels per column over :data:`SLOPE_COLUMNS` columns: it
  ran into a fold, not along the lips);
- an opening grows again (more than :data:`GROW` times its narrowest height so far plus two pixels: a scan's
  dropout joined to the mouth; an opening narrows towards its corners).

The corners are the ends of the walk, cast onto the surface. Nothing is returned when the walk does not start or
when either side's walk, from the middle of MediaPipe's corners, is not :data:`REACH_RATIO` times MediaPipe's half
width (a bridge of surface across an opening stops it short: on a coarse 12k-vertex scan one side stopped at the
middle and the other ran 20 mm on down a crease): then MediaPipe's corners stand.

Measured against the truth (mean of both corners; the scans and detections of benchmarks/fitting.py's zero-click
mode): 20 simulated raw scans, seeds 201-220, 4.61 mm (MediaPipe's, or the ends of a matched scan opening) ->
1.11 mm; held-out seeds 401-420 4.06 -> 1.19 mm; six ICT-FaceKit faces 2.83 -> 2.93 mm (their corner landmarks
sit at the end of the opening, where the walk goes on along the closed fissure; one dropout joined to the mouth is
refused and keeps MediaPipe's). Variants measured and not kept: a stop where an opening's fissure goes on more than
1-2 mm past its end (ICT 3.9-4.1 mm, seeds 201-220 2.0-2.2 mm), a turn limit of 1-1.5 pixels per column (ICT
3.05-3.18 mm, simulated worse), a dropout test on one column's growth rather than the narrowest height (ICT 3.69
mm).
"""

from __future__ import annotations

import numpy as np

VIEW_ANGLE_DEG = 10.0
VIEW_WIDTHS = 1.8  # the view's width in mouth widths (MediaPipe's corner to corner)
VALLEY_MM = 0.5
VALLEY_REACH_MM = 3.0
MAX_SLOPE = 2.0
SLOPE_COLUMNS = 3
GROW = 3.0
UPPER_LIP_SEARCH_MM = 6.0
UPPER_LIP_DROP_MM = 0.5
START_COLUMNS = 12  # how far from the mouth's middle (pixels) the walk may start
REACH_RATIO = (0.6, 1.6)  # each side's walk from the mouth's middle, in MediaPipe's half widths
_CORNERS = (61, 291)  # MediaPipe's mouth corners: the subject's right, left
_INNER_MIDDLE = (13, 14)  # MediaPipe's inner lips at the middle: upper, lower


def mouth_view(renderer, points: np.ndarray, frame: np.ndarray):
    """A close-up of the mouth seen from the front of the face (core.landmarks.View), and MediaPipe's mouth width
    (scan units); `points` MediaPipe's (478, 3) on the scan, `frame` the face's (core.landmarks.Detection)."""
    right, left = points[list(_CORNERS)]
    centre = (right + left) / 2.0
    width = float(np.linalg.norm(left - right))
    distance = VIEW_WIDTHS * width / 2.0 / np.tan(np.radians(VIEW_ANGLE_DEG) / 2.0)
    _, y, z = frame
    view = renderer.render(centre + distance * z, centre, y, VIEW_ANGLE_DEG)
    return view, width


def fissure_mask(height_mm: np.ndarray, pixel_mm: float) -> np.ndarray:
    """(h, w) bool: pixels on the lips' fissure: no surface (NaN) or a valley (see the module docstring)."""
    from scipy import ndimage

    reach = max(2, int(round(VALLEY_REACH_MM / pixel_mm)))
    filled = np.where(np.isnan(height_mm), -1e9, height_mm)
    # the highest point within `reach` rows above (rows r-reach..r-1) and below (r+1..r+reach) each pixel
    above = ndimage.maximum_filter1d(filled, reach, axis=0, origin=(reach - 1) // 2, mode="nearest")
    above = np.vstack([np.full((1, filled.shape[1]), -1e9), above[:-1]])
    below = ndimage.maximum_filter1d(filled, reach, axis=0, origin=-(reach // 2), mode="nearest")
    below = np.vstack([below[1:], np.full((1, filled.shape[1]), -1e9)])
    valley = (above - filled > VALLEY_MM) & (below - filled > VALLEY_MM)
    return np.isnan(height_mm) | valley


def _runs(column: np.ndarray) -> list[tuple[int, int]]:
    """The (first, last) rows of each run of True in a column."""
    padded = np.concatenate([[False], column, [False]])
    changes = np.flatnonzero(padded[1:] != padded[:-1])
    return [(int(a), int(b) - 1) for a, b in zip(changes[::2], changes[1::2])]


def _gap(run: tuple[int, int], row: float) -> float:
    return max(0.0, run[0] - row, row - run[1])


def start_run(mask: np.ndarray, holes: np.ndarray, column: int, row: float, tolerance: float):
    """(column, run) where the walk starts: an opening's run within :data:`START_COLUMNS` of `column` and
    `tolerance` rows of `row`, else the run of `column` nearest `row` (within `tolerance`); None: no fissure there."""
    width = mask.shape[1]
    for offset in sorted(range(-START_COLUMNS, START_COLUMNS + 1), key=abs):
        c = column + offset
        if 0 <= c < width:
            for run in _runs(mask[:, c]):
                if _gap(run, row) <= tolerance and holes[run[0]:run[1] + 1, c].any():
                    return c, run
    if not 0 <= column < width:
        return None
    runs = [run for run in _runs(mask[:, column]) if _gap(run, row) <= tolerance]
    return (column, min(runs, key=lambda run: _gap(run, row))) if runs else None


def walk(mask: np.ndarray, holes: np.ndarray, height: np.ndarray, start: tuple[int, tuple[int, int]],
         step: int) -> tuple[int, float]:
    """Follow the fissure from `start` (column, run) to one side (`step` +1 or -1, see the module docstring);
    returns the last column reached and the fissure's row there (an opening's middle, a valley's lowest pixel)."""
    column, run = start
    hole = bool(holes[run[0]:run[1] + 1, column].any())
    centres = [(run[0] + run[1]) / 2.0]
    narrowest = run[1] - run[0] + 1 if hole else np.inf
    while 0 <= column + step < mask.shape[1]:
        nxt = column + step
        touching = [r for r in _runs(mask[:, nxt]) if r[0] <= run[1] + 1 and r[1] >= run[0] - 1]
        if not touching:
            break
        candidate = min(touching, key=lambda r: abs((r[0] + r[1]) / 2.0 - centres[-1]))
        candidate_hole = bool(holes[candidate[0]:candidate[1] + 1, nxt].any())
        size = candidate[1] - candidate[0] + 1
        if candidate_hole and hole and size > GROW * narrowest + 2:
            break  # an opening grown again: a dropout joined to the mouth
        centre = (candidate[0] + candidate[1]) / 2.0
        if not candidate_hole and len(centres) >= SLOPE_COLUMNS and (
                abs(centre - centres[-SLOPE_COLUMNS]) > MAX_SLOPE * SLOPE_COLUMNS):
            break  # a valley turning steeply: a fold, not the lips
        column, run, hole = nxt, candidate, candidate_hole
        centres.append(centre)
        if hole:
            narrowest = min(narrowest, size)
    if hole:
        return column, (run[0] + run[1]) / 2.0
    depths = height[run[0]:run[1] + 1, column]
    return column, float(run[0] + np.argmin(np.where(np.isnan(depths), np.inf, depths)))


def mouth_relief(renderer, points: np.ndarray, frame: np.ndarray, surface, mm_per_unit: float
                 ) -> dict[str, np.ndarray]:
    """The landmarks the mouth's relief places, on the scan's surface: the corners (``mouth_corner_right``,
    ``mouth_corner_left``, :func:`commissures`) and ``upper_lip_mid`` (:func:`upper_lip_midpoint`), each where it
    was found (an empty dict: MediaPipe's stand). `renderer` a core.landmarks.ScanRenderer of the scan, `points`
    and `frame` as for :func:`mouth_view`, `surface` a core.landmarks._Surface of the scan, `mm_per_unit` the
    scan's unit in mm."""
    view, width = mouth_view(renderer, points, frame)
    if view.depth is None or np.isnan(view.depth).all():
        return {}
    height = -view.depth * mm_per_unit
    pixel_size = view.pixel_size(float(np.nanmedian(view.depth)))
    midline = float(view.pixels_of(points[list(_CORNERS)].mean(axis=0)[None])[0, 0])  # between MediaPipe's corners
    found = dict(commissures(view, height, points, midline, width, pixel_size, mm_per_unit) or {})
    middle = upper_lip_midpoint(view, height, points, midline, pixel_size * mm_per_unit)
    if middle is not None:
        found["upper_lip_mid"] = middle
    if not found:
        return {}
    names = list(found)
    projected = surface.surface.project(np.stack([found[name] for name in names]))[0]
    return dict(zip(names, projected))


def upper_lip_midpoint(view, height: np.ndarray, points: np.ndarray, midline: float,
                       pixel_mm: float) -> np.ndarray | None:
    """The upper lip's midpoint (labrale superius) in the mouth's close-up `view` (its `height` field in mm): on
    the `midline` (the column between MediaPipe's corners), the upper lip's most protruding row within
    :data:`UPPER_LIP_SEARCH_MM` of MediaPipe's point 0 and above its inner lip (point 13), then up to where the
    surface has fallen :data:`UPPER_LIP_DROP_MM` below it (the lip's edge, where it turns up to the philtrum).
    None when the midline there sees no surface. (MediaPipe's point on shaded renders: 3.4 / 3.9 / 3.1 mm from the
    truth on seeds 201-220 / 401-420 / six ICT faces; this 2.0 / 2.1 / 1.5; a drop of 0.25 mm gave 2.4 / 2.5 / 1.2,
    1 mm 1.6 / 1.8 / 1.9.)"""
    column = int(round(midline))
    if not 0 <= column < height.shape[1]:
        return None
    profile = height[:, column]
    top_row = view.pixels_of(points[[0]])[0, 1]
    inner_row = view.pixels_of(points[[13]])[0, 1]
    reach = UPPER_LIP_SEARCH_MM / pixel_mm
    low = int(max(0, np.floor(top_row - reach)))
    high = int(min(len(profile), np.ceil(min(inner_row, top_row + reach))))
    if high <= low or not np.isfinite(profile[low:high]).any():
        return None
    peak = low + int(np.nanargmax(profile[low:high]))
    row = peak
    while row > low and np.isfinite(profile[row - 1]) and profile[peak] - profile[row - 1] <= UPPER_LIP_DROP_MM:
        row -= 1
    point = view.surface_points(np.array([[column, row]], dtype=np.float64))[0]
    return point if np.isfinite(point).all() else None


def commissures(view, height: np.ndarray, points: np.ndarray, midline: float, width: float, pixel_size: float,
                mm_per_unit: float) -> dict[str, np.ndarray] | None:
    """The mouth's corners (``mouth_corner_right``, ``mouth_corner_left``) from the relief of the mouth's close-up
    `view` (its `height` field in mm, the `midline` column between MediaPipe's corners, MediaPipe's mouth `width`
    and the `pixel_size` in scan units; see the module docstring); None: MediaPipe's corners stand."""
    pixel_mm = pixel_size * mm_per_unit
    mask = fissure_mask(height, pixel_mm)
    holes = np.isnan(height)
    middle = view.pixels_of(points[list(_INNER_MIDDLE)]).mean(axis=0)
    if not np.isfinite(middle).all():
        return None
    width_px = width / pixel_size
    start = start_run(mask, holes, int(round(middle[0])), float(middle[1]), 0.15 * width_px)
    if start is None:
        return None
    ends = {}
    for name, step in (("mouth_corner_right", -1), ("mouth_corner_left", 1)):
        column, row = walk(mask, holes, height, start, step)
        if not REACH_RATIO[0] < step * (column - midline) / (width_px / 2.0) < REACH_RATIO[1]:
            return None  # one side's walk stopped short (a bridge across the opening) or ran on past the mouth
        # the corner's pixel on the surface: the end itself, or the next one outward where the end sees an opening
        for reach in range(0, 4):
            c = column + step * reach
            if 0 <= c < mask.shape[1] and not holes[int(round(row)), c]:
                break
        else:
            return None
        ends[name] = view.surface_points(np.array([[c, row]], dtype=np.float64))[0]
    return ends if np.isfinite(np.stack(list(ends.values()))).all() else None
