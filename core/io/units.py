"""Units: a guess of a face scan's unit from its size, and the conversion to millimetres."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from core.errors import MeshError
from core.mesh import Mesh


UNIT_SCALES = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
FACE_SIZE_MM = (120.0, 250.0)  # a face / head is this wide or tall
_TYPICAL_FACE_MM = 180.0


@dataclass(frozen=True)
class UnitGuess:
    """unit: 'mm', 'cm' or 'm'; scale_to_mm: multiply coordinates by this; reason: one sentence for the user;
    confident: whether the size in the guessed unit is a plausible face/head size; recorded: the file records its
    unit (then it is not a guess)."""

    unit: str
    scale_to_mm: float
    reason: str
    confident: bool
    recorded: bool = False


def guess_unit(mesh: Mesh) -> UnitGuess:
    """Guess the unit of `mesh` from its largest bounding-box side, assuming it is a face or a head; the unit the
    file records (``metadata["unit"]``, which Omote's PLY writer writes and reader reads) when it has one.

    A face is about 120-250 mm across (a head with shoulders up to ~600 mm); the unit whose reading of the largest
    side is nearest (on a log scale) to 180 mm wins. Not confident when that reading is outside 50-700 mm.
    """
    recorded = mesh.metadata.get("unit")
    if recorded in UNIT_SCALES:  # written by Omote (clean, fit, synth-scan): read back in it
        return UnitGuess(recorded, UNIT_SCALES[recorded], f"the file records its unit, {recorded}", True, True)
    low, high = mesh.bounds()
    extent = float((high - low).max())
    if extent <= 0:
        return UnitGuess("mm", 1.0, "the mesh has no extent; assuming millimetres", False)
    unit = min(UNIT_SCALES, key=lambda u: abs(np.log(extent * UNIT_SCALES[u] / _TYPICAL_FACE_MM)))
    size_mm = extent * UNIT_SCALES[unit]
    confident = 50.0 <= size_mm <= 700.0
    reason = (f"largest extent {extent:.4g} file units = {size_mm:.0f} mm if the file is in {unit}; a face is about "
              f"{FACE_SIZE_MM[0]:.0f}-{FACE_SIZE_MM[1]:.0f} mm across" + ("" if confident else " (unsure: not face-sized in any unit)"))
    return UnitGuess(unit, UNIT_SCALES[unit], reason, confident)


def to_millimetres(mesh: Mesh, unit: str) -> Mesh:
    """`mesh` with coordinates converted from `unit` ('mm', 'cm' or 'm') to millimetres."""
    if unit not in UNIT_SCALES:
        raise MeshError(f"unknown unit {unit!r}; use one of {', '.join(UNIT_SCALES)}")
    return replace(mesh.with_vertices(mesh.vertices * UNIT_SCALES[unit]), metadata={**mesh.metadata, "unit": "mm"})


