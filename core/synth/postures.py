"""The nine postures as anatomically motivated deformations of a neutral face.

Each posture is a small set of amplitudes (:data:`POSTURE_AMPLITUDES`) driving five displacement fields, all
defined on the identity's frontal coordinates (so they follow its own mouth corners, lips and jaw):

* jaw rotation about the temporomandibular axis (the x-parallel line through the joints, ~16 mm above subnasale
  level and 12 mm in front of the ear-canal line), weighted by :func:`jaw_weight` (0 on the upper lip and above,
  1 on the lower lip and chin, soft-tissue falloff across the cheeks towards the joint);
* mouth-corner displacement (outward/up/back for smiles and /i/, inward and forward for rounding), a Gaussian
  field around each corner whose gradient stays below 1 so the lips never fold;
* lip protrusion (forward movement of both lips, strongest at the vermilion);
* upper-lip raise and lower-lip depression (separating the lips independently of the jaw, e.g. ``clenched``);
* cheek raise (smiles) and lip closure (bringing the inner lips towards each other, never closer than
  ``MIN_LIP_GAP``: a closure amplitude c keeps (1 - c) of the neutral gap, c <= 0.8).

A :class:`PostureStyle` scales the amplitudes per subject (see :mod:`core.synth.generate` for how styles are
drawn from the subject's shape and an idiosyncratic part).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.database import POSTURES
from core.errors import OmoteError
from core.synth import face

MIN_LIP_GAP = 0.3

# jaw (deg), corner_out, corner_up, corner_back, protrude, upper_raise, lower_drop (mm), cheek (mm), close (0..0.8)
_FIELDS = ("jaw", "corner_out", "corner_up", "corner_back", "protrude", "upper_raise", "lower_drop", "cheek", "close")
_TABLE = {
    "neutral":      (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    "i":            (4.0, 4.5, 1.0, 1.0, -0.5, 1.2, 0.8, 0.8, 0.0),
    "o":            (10.0, -6.5, 0.0, -1.5, 4.0, 1.0, 0.8, 0.0, 0.0),
    "u":            (5.0, -10.0, 0.0, -2.5, 7.0, 0.5, 0.4, 0.0, 0.0),
    "wide_open":    (24.0, -2.0, -1.0, 0.0, 0.0, 1.5, 1.0, 0.0, 0.0),
    "clenched":     (0.0, 3.0, 0.5, 0.5, 0.5, 3.5, 3.5, 0.5, 0.0),
    "protrusion":   (1.5, -9.0, 0.0, -3.0, 10.0, 0.0, 0.0, 0.0, 0.5),
    "open_smile":   (8.0, 7.0, 6.5, 3.0, -0.5, 2.0, 1.0, 3.0, 0.0),
    "closed_smile": (0.0, 6.5, 4.5, 3.0, -1.0, 0.0, 0.0, 2.5, 0.5),
}
POSTURE_AMPLITUDES: dict[str, dict[str, float]] = {
    name: dict(zip(_FIELDS, values)) for name, values in _TABLE.items()
}
TMJ_ABOVE_SUBNASALE = 16.0
TMJ_Z = 12.0


@dataclass(frozen=True)
class PostureStyle:
    """Per-subject gains (1 = the table amplitude): jaw opening, smile (corner pull and cheek raise), lip spreading
    (/i/), rounding (corner inward movement), protrusion (forward lip movement), lip separation."""

    jaw: float = 1.0
    smile: float = 1.0
    spread: float = 1.0
    rounding: float = 1.0
    protrusion: float = 1.0
    separation: float = 1.0


def check_posture(name: str) -> str:
    if name not in POSTURES:
        raise OmoteError(f"unknown posture {name!r}; postures are {', '.join(POSTURES)}")
    return name


def amplitudes(posture: str, style: PostureStyle) -> dict[str, float]:
    """The posture's table amplitudes scaled by a subject's style."""
    table = dict(POSTURE_AMPLITUDES[check_posture(posture)])
    smile = posture in ("open_smile", "closed_smile")
    corner_gain = style.smile if smile else style.spread if table["corner_out"] > 0 else style.rounding
    table["jaw"] *= style.jaw
    for key in ("corner_out", "corner_up", "corner_back"):
        table[key] *= corner_gain
    table["cheek"] *= style.smile
    table["protrude"] *= style.protrusion if table["protrude"] > 0 else 1.0
    table["upper_raise"] *= style.separation
    table["lower_drop"] *= style.separation
    table["close"] = min(table["close"], 0.8)
    return table


def mouth_line(x: np.ndarray, a: face.Anatomy) -> np.ndarray:
    """Height of the line separating what follows the mandible from the rest, at arc x, (n,) -> (n,):
    the mouth slit between the corners, then rising towards the temporomandibular joint."""
    ax = np.abs(x)
    tmj_y = a.y_sn + TMJ_ABOVE_SUBNASALE
    span = max(face.X_SIDE - a.x_ch, 1.0)
    return a.y_sto + (tmj_y - a.y_sto) * (np.maximum(ax - a.x_ch, 0) / span) ** 1.3


def jaw_weight(frontal: np.ndarray, a: face.Anatomy) -> np.ndarray:
    """How much each point follows the mandible, (n, 2) frontal -> (n,) in [0, 1]: 0 on the upper inner lip, 1 on
    the lower inner lip and chin, a soft-tissue falloff across the cheeks towards the joint."""
    x, y = frontal[:, 0], frontal[:, 1]
    ax = np.abs(x)
    width = 2 * face.mouth_gap(a, x) + 0.45 * np.maximum(ax - 0.8 * a.x_ch, 0) + 1e-3
    return face._smoothstep((mouth_line(x, a) - y) / width + 0.5)


def deform(neutral: np.ndarray, frontal: np.ndarray, a: face.Anatomy, posture: str,
           style: PostureStyle = PostureStyle()) -> np.ndarray:
    """The posture of a neutral face.

    neutral : (n, 3) mm; frontal : (n, 2) the identity's frontal coordinates of the same vertices; a : its Anatomy.
    Returns a new (n, 3) array (the inputs are not modified).
    """
    amp = amplitudes(posture, style)
    points = np.array(neutral, dtype=np.float64, copy=True)
    if posture == "neutral":
        return points
    x, y = frontal[:, 0], frontal[:, 1]
    ax, side = np.abs(x), np.where(x >= 0, 1.0, -1.0)
    jaw = jaw_weight(frontal, a)
    gap = face.mouth_gap(a, x)
    lips = face._gauss(ax / (1.05 * a.x_ch), (y - a.y_sto) / 11.0)
    # lip separation / closure (in y), before the rotation so it rides on the jaw
    upper_field = face._gauss(ax / (0.85 * a.x_ch), (y - a.y_sto - 3.0) / 8.0) * (1 - jaw)
    lower_field = face._gauss(ax / (0.85 * a.x_ch), (y - a.y_sto + 3.0) / 9.0) * jaw
    inner = face._gauss((y - a.y_sto) / 3.5)
    points[:, 1] += amp["upper_raise"] * upper_field - amp["lower_drop"] * lower_field
    points[:, 1] += amp["close"] * gap * inner * (jaw - (1 - jaw))
    # lip protrusion (forward, a little eversion of the vermilion)
    points[:, 2] += amp["protrude"] * lips
    points[:, 1] += 0.15 * max(amp["protrude"], 0.0) * lips * ((1 - jaw) - jaw)
    # mouth corners
    radius_x = 16.0 if amp["corner_out"] < 0 else 14.0
    corner = face._gauss((ax - a.x_ch) / radius_x, (y - a.y_sto) / 12.0)
    points[:, 0] += side * amp["corner_out"] * corner
    points[:, 1] += amp["corner_up"] * corner
    points[:, 2] -= amp["corner_back"] * corner
    # cheek raise (smiles): malar fat pad up and slightly forward, nasolabial fold deepens
    cheek = face._gauss((ax - a.x_ch - 10) / 16.0, (y - a.y_sn + 2) / 14.0)
    points[:, 1] += amp["cheek"] * cheek
    points[:, 2] += 0.5 * amp["cheek"] * cheek
    # jaw rotation about the temporomandibular axis
    angle = np.radians(amp["jaw"]) * 0.95 * jaw
    pivot_y, pivot_z = a.y_sn + TMJ_ABOVE_SUBNASALE, TMJ_Z
    dy, dz = points[:, 1] - pivot_y, points[:, 2] - pivot_z
    cos, sin = np.cos(angle), np.sin(angle)
    points[:, 1] = pivot_y + dy * cos - dz * sin
    points[:, 2] = pivot_z + dy * sin + dz * cos
    return points
