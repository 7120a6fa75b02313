"""The procedural face surface and the anthropometric identity model.

Frame and origin (shared by the generic mesh, every generated face and every posture):
millimetres, x to the subject's left, y up, z out of the face. The origin is on the midsagittal plane (x = 0), at the
height of the inner eye corners (y = 0) and on the vertical line through the ear canals (z = 0), so the face front
lies at z ~ 80..110 and the temporomandibular joints at about (+-50, -28, +12).

A face point is addressed by *frontal coordinates* (X, Y): X is the arc length (mm) around a horizontal ellipse
(the "base head", half-width W(Y), depth D(Y)) measured from the midline, positive to the subject's left; Y is the
height. The surface is the base ellipse plus a relief h(X, Y) along the base's horizontal normal:

    p(X, Y) = (W sin(phi), Y, D cos(phi)) + h(X, Y) * n(phi),   arc(phi; W, D) = |X|

The relief is a sum of anatomical fields placed relative to the identity's landmarks: forehead and frontal
eminences, glabella, brow ridges, orbits with the eyeballs under the eyelids, the nose (dorsum, tip lobule,
columella, alae with their creases, nostril pits), cheekbones and cheek fullness, zygomatic arches, temples,
nasolabial folds, the maxillary "muzzle", philtrum, lips with vermilion that rolls into the mouth hole, commissure
dimples, labiomental fold, chin, and the turn under the mandible. The generic mesh's vertices carry reference
frontal coordinates (those of the mean identity); an identity moves them with a smooth monotone warp onto its own
landmark positions (:func:`identity_frontal`) before the surface is evaluated.

Identity model (:class:`Identity`): anthropometric measurements in mm with means and SDs per sex and population
group, correlated through a four-factor model (general size, width, height, lips), plus smooth random individual
detail. The caliper measurements are modelled on the adult norms of Farkas (1994, North American white) and
Farkas et al. (2005, "International anthropometric study of facial morphology in various ethnic groups/races",
J Craniofac Surg 16:615-646; Chinese/Japanese/Korean pooled as "asian", African-American as "black"). The numbers in
``MEASUREMENT_TABLE`` are approximations of those norms, rounded to 0.5 mm and written down without the original
tables at hand: they give the right magnitudes and the reported sex and group differences, but they have not been
checked value by value against the publications and must not be cited as Farkas' figures. The shape parameters below the caliper rows (brow prominence,
bridge height, lip and chin protrusion, cheek fullness, forehead slope, canthal tilt) are Omote's own choices guided
by the qualitative group and sex differences reported in that literature; they are not caliper norms.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
from scipy.interpolate import PchipInterpolator

from core.errors import OmoteError

SEXES = ("male", "female")
GROUPS = ("asian", "white", "black")

# name: (landmark definition, {(sex, group): (mean, sd)}) -- order of cells: asian m/f, white m/f, black m/f.
_CELLS = [(s, g) for g in GROUPS for s in SEXES]
_TABLE_ROWS = {
    # caliper measurements modelled on Farkas 1994 / Farkas et al. 2005 (approximate, see the module docstring), mm
    "face_width": ("zy-zy, bizygomatic width", [(142, 6.0), (134, 5.5), (137, 5.5), (129, 5.0), (139, 6.0), (131, 5.5)]),
    "face_height": ("n-gn, morphological face height", [(120, 6.0), (112, 5.5), (122, 6.5), (112, 5.5), (123, 7.0), (114, 6.0)]),
    "forehead_height": ("tr-n, forehead height", [(60, 6.0), (57, 5.5), (61, 6.5), (58, 6.0), (62, 6.5), (58, 6.0)]),
    "nose_height": ("n-sn, nose height", [(53, 3.5), (50, 3.0), (54, 3.5), (50, 3.0), (51, 4.0), (48, 3.5)]),
    "nose_width": ("al-al, nose width", [(39, 3.0), (36, 2.5), (35, 2.5), (31.5, 2.0), (44, 3.5), (40, 3.0)]),
    "nose_protrusion": ("sn-prn, nasal tip protrusion", [(17, 2.0), (16, 1.8), (20, 2.0), (18.5, 1.8), (17.5, 2.0), (16.5, 2.0)]),
    "mouth_width": ("ch-ch, mouth width", [(51, 3.5), (48, 3.0), (53, 3.5), (50, 3.0), (56, 4.0), (52, 3.5)]),
    "upper_lip_height": ("sn-sto, upper lip height", [(22, 2.3), (20.5, 2.0), (22, 2.3), (20, 2.0), (23, 2.5), (21, 2.2)]),
    "upper_vermilion": ("ls-sto, upper vermilion height", [(9, 1.5), (8.5, 1.4), (9, 1.5), (8.5, 1.3), (12, 2.0), (11, 1.8)]),
    "lower_vermilion": ("sto-li, lower vermilion height", [(10, 1.6), (9.5, 1.5), (10, 1.7), (9.5, 1.5), (13, 2.0), (12, 1.8)]),
    "lower_face_height": ("sto-gn, lower face height", [(45, 3.8), (41.5, 3.3), (46, 3.8), (42, 3.3), (49, 4.2), (45, 3.8)]),
    "intercanthal_width": ("en-en, intercanthal width", [(36, 3.0), (35, 2.7), (33, 2.5), (32, 2.3), (36, 3.0), (34.5, 2.8)]),
    "biocular_width": ("ex-ex, biocular width", [(92, 4.0), (89, 3.8), (91, 3.5), (88, 3.3), (96, 4.2), (92, 4.0)]),
    "jaw_width": ("go-go, bigonial width", [(104, 6.5), (96, 6.0), (97, 6.0), (89, 5.5), (100, 6.5), (93, 6.0)]),
    # shape parameters (Omote's choices, see the module docstring)
    "brow_prominence": ("brow-ridge relief, mm", [(3.5, 1.0), (2.2, 0.8), (5.0, 1.2), (3.0, 1.0), (4.5, 1.2), (3.0, 1.0)]),
    "bridge_height": ("nasal bridge height over the inner canthi, mm", [(9, 2.0), (8.5, 2.0), (13, 2.0), (12, 2.0), (10, 2.0), (9, 2.0)]),
    "lip_protrusion": ("extra lip protrusion, mm", [(1.5, 1.5), (1.5, 1.5), (0, 1.5), (0, 1.5), (3.5, 1.8), (3.0, 1.8)]),
    "chin_protrusion": ("extra chin protrusion, mm", [(0, 2.0), (-0.5, 2.0), (2, 2.0), (1, 2.0), (1, 2.0), (0, 2.0)]),
    "cheek_fullness": ("cheek soft-tissue fullness, mm", [(1.5, 1.5), (2.0, 1.5), (0, 1.5), (0.5, 1.5), (1.0, 1.5), (1.5, 1.5)]),
    "forehead_slope": ("forehead inclination behind vertical, degrees", [(9, 4.0), (6, 4.0), (12, 4.0), (8, 4.0), (11, 4.0), (8, 4.0)]),
    "canthal_tilt": ("palpebral fissure inclination, degrees", [(8, 2.5), (9, 2.5), (4, 2.0), (5, 2.0), (6, 2.0), (7, 2.0)]),
}
MEASUREMENTS = tuple(_TABLE_ROWS)
DERIVED = ("face_height",)  # n-gn = n-sn + sn-sto + sto-gn; its row is used only to check generated faces
SAMPLED = tuple(m for m in MEASUREMENTS if m not in DERIVED)
MEASUREMENT_TABLE: dict[str, dict[tuple[str, str], tuple[float, float]]] = {
    name: {cell: (float(mean), float(sd)) for cell, (mean, sd) in zip(_CELLS, row)}
    for name, (_, row) in _TABLE_ROWS.items()
}
MEASUREMENT_DEFINITIONS = {name: text for name, (text, _) in _TABLE_ROWS.items()}

# Four-factor correlation model: loadings on (size, width, height, lips). Typical inter-measurement correlations
# of facial dimensions within a sex/group are 0.2-0.5; these loadings give correlations in that range.
_LOADINGS = {
    "face_width": (0.45, 0.55, 0, 0), "jaw_width": (0.40, 0.50, 0, 0), "biocular_width": (0.40, 0.40, 0, 0),
    "intercanthal_width": (0.25, 0.30, 0, 0), "nose_width": (0.35, 0.30, 0, 0), "mouth_width": (0.35, 0.30, 0, 0.1),
    "forehead_height": (0.30, 0, 0.30, 0), "nose_height": (0.45, 0, 0.50, 0), "upper_lip_height": (0.35, 0, 0.40, 0),
    "lower_face_height": (0.45, 0, 0.50, 0), "nose_protrusion": (0.35, 0, 0.20, 0),
    "upper_vermilion": (0.15, 0, 0, 0.70), "lower_vermilion": (0.15, 0, 0, 0.70), "lip_protrusion": (0, 0, 0, 0.40),
    "brow_prominence": (0.30, 0, 0, 0), "bridge_height": (0.30, 0, 0, 0), "chin_protrusion": (0.20, 0, 0.2, 0),
    "cheek_fullness": (0.10, 0.2, 0, 0), "forehead_slope": (0.10, 0, 0, 0), "canthal_tilt": (0, 0, 0, 0),
}


def correlation_matrix() -> np.ndarray:
    """(len(SAMPLED), len(SAMPLED)) correlation of the sampled measurements within one sex/group cell."""
    loadings = np.array([_LOADINGS[name] for name in SAMPLED], dtype=float)
    correlation = loadings @ loadings.T
    np.fill_diagonal(correlation, 1.0)
    return correlation


def check_cell(sex: str, group: str) -> None:
    if sex not in SEXES:
        raise OmoteError(f"unknown sex {sex!r}; use one of {', '.join(SEXES)}")
    if group not in GROUPS:
        raise OmoteError(f"unknown population group {group!r}; use one of {', '.join(GROUPS)}")


@dataclass(frozen=True)
class Identity:
    """One synthetic person: sex, group, age, measurements (mm or as documented per row) and a detail seed.

    measurements : name -> value for every name in SAMPLED.
    detail_seed : seeds the low-frequency individual displacement field; None for a face without detail.
    detail_amplitude : RMS of that field in mm.
    """

    sex: str
    group: str
    measurements: dict[str, float]
    age: int = 30
    detail_seed: int | None = None
    detail_amplitude: float = 0.6

    def z_scores(self) -> dict[str, float]:
        """Each measurement in SDs from the mean of the identity's own sex/group cell."""
        return {name: (value - MEASUREMENT_TABLE[name][(self.sex, self.group)][0])
                / MEASUREMENT_TABLE[name][(self.sex, self.group)][1]
                for name, value in self.measurements.items()}


def all_measurements(identity: Identity) -> dict[str, float]:
    """The sampled measurements plus the derived face height n-gn = n-sn + sn-sto + sto-gn (frontal layout)."""
    m = dict(identity.measurements)
    m["face_height"] = m["nose_height"] + m["upper_lip_height"] + m["lower_face_height"]
    return m


def mean_measurements(sex: str | None = None, group: str | None = None) -> dict[str, float]:
    """Table means of one cell, or the unweighted mean over the cells matching the given sex and/or group."""
    cells = [(s, g) for s, g in _CELLS if sex in (None, s) and group in (None, g)]
    if not cells:
        check_cell(sex or SEXES[0], group or GROUPS[0])
    return {name: float(np.mean([MEASUREMENT_TABLE[name][c][0] for c in cells])) for name in SAMPLED}


def mean_identity(sex: str | None = None, group: str | None = None) -> Identity:
    """The mean face of a cell (or of all cells): the generic mesh is built on ``mean_identity()``."""
    if sex is not None or group is not None:
        check_cell(sex or SEXES[0], group or GROUPS[0])
    return Identity(sex or "male", group or "white", mean_measurements(sex, group), detail_seed=None)


def sample_identity(rng: np.random.Generator, sex: str, group: str, age: int = 30, z_limit: float = 2.5) -> Identity:
    """A random identity of one sex/group: correlated normal measurements, truncated at +-z_limit SD."""
    check_cell(sex, group)
    cholesky = _cholesky()
    z = cholesky @ rng.standard_normal(len(SAMPLED))
    z = np.clip(z, -z_limit, z_limit)
    measurements = {name: MEASUREMENT_TABLE[name][(sex, group)][0] + z[k] * MEASUREMENT_TABLE[name][(sex, group)][1]
                    for k, name in enumerate(SAMPLED)}
    return Identity(sex, group, measurements, age=age, detail_seed=int(rng.integers(2**31)))


@lru_cache(maxsize=1)
def _cholesky() -> np.ndarray:
    return np.linalg.cholesky(correlation_matrix())


# -- anatomy: landmark positions in frontal coordinates -------------------------------------------------------------

Y_NASION = 7.0        # soft nasion above the inner-canthus level
X_ZYGION = 92.0       # arc position of the zygion (most lateral cheekbone point), reference
X_GONION = 86.0       # arc position of the gonion (jaw angle), reference
X_SIDE = 112.0        # arc position of the template's side boundary (in front of the ears)


@dataclass(frozen=True)
class Anatomy:
    """Frontal landmark positions (mm) and relief amplitudes of one face; produced by :func:`anatomy_of`.

    y_* : heights of trichion, glabella, nasion, pronasale, subnasale, labrale superius, stomion, labrale inferius,
        sublabiale, pogonion, gnathion, gonion. x_* : half-widths (arc) of endocanthion, exocanthion, alare,
        cheilion. width_scale / jaw_scale multiply the base head half-width at the cheekbones / jaw angle.
    """

    y_tr: float; y_g: float; y_n: float; y_prn: float; y_sn: float; y_ls: float; y_sto: float; y_li: float
    y_sl: float; y_pg: float; y_gn: float; y_go: float
    x_en: float; x_ex: float; x_al: float; x_ch: float
    width_scale: float = 1.0
    jaw_scale: float = 1.0
    nose_tip: float = 19.0
    bridge: float = 11.0
    brow: float = 4.0
    lips: float = 1.5
    chin: float = 1.0
    cheek: float = 1.0
    forehead_slope: float = 9.0
    canthal_tilt: float = 6.0
    mouth_gap: float = 0.8

    def vertical_knots(self) -> np.ndarray:
        return np.array([self.y_tr + 40, self.y_tr, self.y_g, self.y_n, 0.0, self.y_prn, self.y_sn, self.y_ls,
                         self.y_sto, self.y_li, self.y_sl, self.y_pg, self.y_gn, self.y_gn - 40])


def anatomy_from_measurements(m: dict[str, float]) -> Anatomy:
    """Frontal landmark layout before calibration: the measurements read as frontal distances."""
    y_n = Y_NASION
    y_sn = y_n - m["nose_height"]
    y_sto = y_sn - m["upper_lip_height"]
    y_gn = y_sto - m["lower_face_height"]
    return Anatomy(
        y_tr=y_n + m["forehead_height"], y_g=y_n + 13.0, y_n=y_n, y_prn=y_sn + 0.3 * m["nose_protrusion"] + 2.0,
        y_sn=y_sn, y_ls=y_sto + m["upper_vermilion"], y_sto=y_sto, y_li=y_sto - m["lower_vermilion"],
        y_sl=y_sto - m["lower_vermilion"] - 0.3 * (m["lower_face_height"] - m["lower_vermilion"]),
        y_pg=y_gn + 0.28 * m["lower_face_height"], y_gn=y_gn, y_go=y_sto - 0.32 * m["lower_face_height"],
        x_en=m["intercanthal_width"] / 2, x_ex=m["biocular_width"] / 2, x_al=m["nose_width"] / 2,
        x_ch=m["mouth_width"] / 2,
        width_scale=m["face_width"] / 137.0, jaw_scale=m["jaw_width"] / 99.0, nose_tip=m["nose_protrusion"],
        bridge=m["bridge_height"], brow=m["brow_prominence"], lips=m["lip_protrusion"], chin=m["chin_protrusion"],
        cheek=m["cheek_fullness"], forehead_slope=m["forehead_slope"], canthal_tilt=m["canthal_tilt"],
    )


# -- small vectorised helpers -------------------------------------------------------------------------------------


def _gauss(*scaled: np.ndarray) -> np.ndarray:
    r2 = sum(s * s for s in scaled)
    return np.exp(-r2)


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _softplus(t: np.ndarray) -> np.ndarray:
    return np.logaddexp(0.0, t)


def polyline_distance(points: np.ndarray, polyline: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from 2D points to a polyline, signed (+ on the right of the walking direction), and the arc
    parameter of the nearest point in [0, 1].

    points : (n, 2); polyline : (k, 2). Returns (n,) signed distance, (n,) arc fraction.
    """
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    seg_len2 = np.maximum((ab ** 2).sum(1), 1e-12)
    # per coordinate, (n, k) arrays only: the same arithmetic as the (n, k, 2) form, without its temporaries
    px, py = points[:, :1], points[:, 1:2]
    apx, apy = px - a[:, 0], py - a[:, 1]
    t = np.clip((apx * ab[:, 0] + apy * ab[:, 1]) / seg_len2, 0, 1)
    dx, dy = px - (a[:, 0] + t * ab[:, 0]), py - (a[:, 1] + t * ab[:, 1])
    d2 = dx * dx + dy * dy
    k = d2.argmin(1)
    rows = np.arange(len(points))
    cross = ab[k, 0] * apy[rows, k] - ab[k, 1] * apx[rows, k]
    distance = np.sqrt(d2[rows, k]) * np.where(cross > 0, -1.0, 1.0)
    lengths = np.sqrt(seg_len2)
    cumulative = np.concatenate([[0], np.cumsum(lengths)])
    arc = (cumulative[k] + t[rows, k] * lengths[k]) / cumulative[-1]
    return distance, arc


# -- landmark curves in frontal coordinates (half face, X >= 0) ----------------------------------------------------


def mouth_gap(anatomy: Anatomy, x: np.ndarray) -> np.ndarray:
    """Half-height of the mouth hole (inner lip contour) at arc position x, (n,) -> (n,); 0 beyond the corners."""
    s = np.clip(np.abs(x) / anatomy.x_ch, 0, 1)
    return anatomy.mouth_gap * (1 - s * s) * (1 + 0.25 * s)


def upper_lip_contour(anatomy: Anatomy, x: np.ndarray) -> np.ndarray:
    """Height of the upper vermilion border (with Cupid's bow) at arc position x."""
    s = np.clip(np.abs(x) / anatomy.x_ch, 0, 1)
    height = anatomy.y_ls - anatomy.y_sto
    bow = 0.10 * height * np.exp(-((s - 0.17) / 0.09) ** 2) - 0.06 * height * np.exp(-(s / 0.06) ** 2)
    return anatomy.y_sto + height * (1 - s ** 2.2) ** 0.75 + bow


def lower_lip_contour(anatomy: Anatomy, x: np.ndarray) -> np.ndarray:
    """Height of the lower vermilion border at arc position x."""
    s = np.clip(np.abs(x) / anatomy.x_ch, 0, 1)
    return anatomy.y_sto - (anatomy.y_sto - anatomy.y_li) * (1 - s ** 2.0) ** 0.8


def eye_contour(anatomy: Anatomy, t: np.ndarray, upper: bool) -> np.ndarray:
    """Left palpebral fissure (eyelid margin) at parameter t in [0, 1] from endocanthion to exocanthion, (k, 2)."""
    x = anatomy.x_en + t * (anatomy.x_ex - anatomy.x_en)
    tilt = np.tan(np.radians(anatomy.canthal_tilt)) * (anatomy.x_ex - anatomy.x_en)
    base = tilt * t
    if upper:
        lid = 10.5 * (np.sin(np.pi * t ** 0.85) ** 0.9) * 0.55
    else:
        lid = -4.2 * np.sin(np.pi * t ** 1.15) ** 0.9
    return np.column_stack([x, base + lid])


def eye_center(anatomy: Anatomy) -> tuple[float, float]:
    tilt = np.tan(np.radians(anatomy.canthal_tilt)) * (anatomy.x_ex - anatomy.x_en)
    return 0.5 * (anatomy.x_en + anatomy.x_ex) + 1.0, 0.5 * tilt + 1.2


def brow_curve(anatomy: Anatomy) -> np.ndarray:
    """Left eyebrow centre line, medial to lateral, (k, 2)."""
    xe, ye = eye_center(anatomy)
    xs = np.array([anatomy.x_en - 3, anatomy.x_en + 4, xe, anatomy.x_ex - 2, anatomy.x_ex + 6])
    ys = np.array([15.5, 17.5, 19.0, 17.5, 14.0]) + ye - 2.0 + 0.25 * (anatomy.y_g - Y_NASION - 13.0)
    return np.column_stack([xs, ys])


def jaw_curve(anatomy: Anatomy, samples: int = 40) -> np.ndarray:
    """Right-to-left walk of the mandible's lower border on the left half: chin (X=0) to below the ear, (k, 2).

    Walking from the chin outward, the outside of the face (under the jaw) is on the right-hand side.
    """
    go_y = anatomy.y_go
    control = np.array([
        [0.0, anatomy.y_gn], [22.0, anatomy.y_gn + 2.5], [45.0, anatomy.y_gn + 9.0], [66.0, go_y - 12.0],
        [X_GONION - 4, go_y - 2.0], [X_GONION + 6, go_y + 8.0], [X_GONION + 14, go_y + 24.0],
        [X_SIDE, anatomy.y_sn - 2.0],
    ])
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(control, axis=0), axis=1))])
    t = np.linspace(0, arc[-1], samples)
    return np.column_stack([PchipInterpolator(arc, control[:, 0])(t), PchipInterpolator(arc, control[:, 1])(t)])


def nasolabial_curve(anatomy: Anatomy) -> np.ndarray:
    return np.array([[anatomy.x_al + 1.5, anatomy.y_sn + 6.0], [anatomy.x_al + 5.0, anatomy.y_sn - 6.0],
                     [anatomy.x_ch + 3.0, anatomy.y_sto - 4.0], [anatomy.x_ch + 5.0, anatomy.y_sto - 12.0]])


# -- the base head --------------------------------------------------------------------------------------------------

_W_KNOTS = np.array([[-175, 44], [-135, 47], [-105, 52], [-80, 58], [-50, 66], [-20, 72], [0, 73], [25, 71],
                     [50, 67], [80, 60], [120, 52]], dtype=float)
_D_KNOTS = np.array([[-175, 70], [-135, 80], [-105, 86], [-75, 89], [-45, 88], [-15, 87], [0, 87.5], [20, 89.5],
                     [40, 89], [80, 86], [120, 82]], dtype=float)
_W_BASE = PchipInterpolator(_W_KNOTS[:, 0], _W_KNOTS[:, 1], extrapolate=True)
_D_BASE = PchipInterpolator(_D_KNOTS[:, 0], _D_KNOTS[:, 1], extrapolate=True)
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(10)


def base_head(y: np.ndarray, anatomy: Anatomy) -> tuple[np.ndarray, np.ndarray]:
    """Half-width W and depth D (mm) of the base ellipse at heights y, (n,) -> (n,), (n,)."""
    band_zygoma = _gauss((y + 10) / 35)
    band_jaw = _gauss((y - anatomy.y_go) / 30)
    width = _W_BASE(y) * (1 + (anatomy.width_scale - 1) * band_zygoma + (anatomy.jaw_scale - 1) * band_jaw)
    slope = np.tan(np.radians(anatomy.forehead_slope))
    depth = _D_BASE(y) - slope * 6.0 * _softplus((y - anatomy.y_g) / 6.0) + 3.0
    return width, depth


def _ellipse_arc(phi: np.ndarray, width: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length from the front (phi=0) along x = W sin(phi), z = D cos(phi), and its derivative."""
    nodes = 0.5 * phi[:, None] * (_GAUSS_X[None] + 1)
    speed = np.sqrt((width[:, None] * np.cos(nodes)) ** 2 + (depth[:, None] * np.sin(nodes)) ** 2)
    arc = 0.5 * phi * (speed * _GAUSS_W[None]).sum(1)
    return arc, np.sqrt((width * np.cos(phi)) ** 2 + (depth * np.sin(phi)) ** 2)


def ellipse_angle(arc: np.ndarray, width: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Angle phi >= 0 at which the ellipse arc from the front equals `arc` (>= 0); Newton iterations."""
    phi = arc / width
    for _ in range(5):
        value, speed = _ellipse_arc(phi, width, depth)
        phi = np.clip(phi - (value - arc) / speed, 0.0, np.pi * 0.95)
    return phi


# -- the relief --------------------------------------------------------------------------------------------------


def relief(x: np.ndarray, y: np.ndarray, a: Anatomy) -> np.ndarray:
    """Depth offset h (mm, along the base normal) at frontal coordinates (x, y), (n,) -> (n,). Symmetric in x."""
    ax = np.abs(x)
    h = np.zeros_like(x)
    xe, ye = eye_center(a)
    # forehead: frontal eminences, glabella, temples
    h += 1.6 * _gauss((ax - 26) / 16, (y - a.y_g - 24) / 16)
    h += 1.8 * _gauss(ax / 13, (y - a.y_g) / 8)
    h -= 4.5 * _gauss((ax - 80) / 13, (y - 18) / 20)
    # brow ridges, along the brow line
    brow = brow_curve(a)
    d_brow, s_brow = polyline_distance(np.column_stack([ax, y]), brow)
    h += a.brow * _gauss((d_brow + 1.5) / 7.0) * (0.55 + 0.45 * np.sin(np.pi * np.clip(s_brow * 1.1, 0, 1)))
    # orbit hollow, eyeball under the lids, lower lid / tear trough
    h -= 8.5 * _gauss((ax - xe) / 16.5, (y - ye) / 12.0)
    r_eye = np.sqrt(((ax - xe) / 13.5) ** 2 + ((y - ye) / 12.0) ** 2)
    h += 6.0 * np.clip(1 - r_eye ** 2, 0, 1) ** 1.6
    h += 1.0 * _gauss((ax - xe) / 10, (y - ye + 11) / 3.0)
    # cheekbones, cheek fullness, zygomatic arches
    h += 5.0 * _gauss((ax - 47) / 17, (y + 20) / 14)
    h += a.cheek * _gauss((ax - 42) / 20, (y - a.y_sto - 22) / 20)
    h += 2.0 * _gauss((ax - 82) / 14, (y + 8) / 7)
    h += _nose(x, y, a)
    # nasolabial fold: crease on the line, fuller cheek lateral to it
    d_nl, s_nl = polyline_distance(np.column_stack([ax, y]), nasolabial_curve(a))
    along = np.sin(np.pi * np.clip(s_nl, 0, 1)) ** 0.5
    h += (1.8 * _smoothstep(-d_nl / 6 + 0.5) * _gauss(d_nl / 12) - 1.1 * _gauss(d_nl / 2.2)) * along
    # maxillary and mandibular arch ("muzzle"): the mouth region is convex and forward
    h += 6.0 * _gauss(ax / 31, (y - a.y_sto) / 26)
    h += _lips(x, y, a)
    # chin and the turn under the mandible
    h += (3.8 + a.chin) * _gauss(ax / 16, (y - a.y_pg) / 10)
    d_jaw, s_jaw = polyline_distance(np.column_stack([ax, y]), jaw_curve(a))
    taper = 1 - 0.85 * _smoothstep((s_jaw - 0.55) / 0.45)
    h -= 2.2 * 2.5 * _softplus(d_jaw / 2.5) * taper
    h += 1.0 * _gauss((d_jaw + 4) / 4) * _smoothstep((ax - 30) / 30)
    return h


def _nose(x: np.ndarray, y: np.ndarray, a: Anatomy) -> np.ndarray:
    """Nose relief: dorsum from the nasion, tip lobule, columella down to subnasale, alae, crease, nostril pits."""
    ax = np.abs(x)
    tip = a.nose_tip * 0.95
    root = max(a.bridge - 6.0, 0.5)
    # dorsum and tip: t = 0 at nasion .. 1 at pronasale
    t = np.clip((a.y_n + 4 - y) / (a.y_n + 4 - a.y_prn), 0, 1)
    height = root + (tip - root) * t ** 1.35
    width = 6.5 + (a.x_al * 0.62 - 6.5) * t ** 1.6 + 1.5 * _gauss((y - a.y_prn) / 5)
    # below the tip: the lobule rounds under towards subnasale
    u = np.clip((y - a.y_sn) / (a.y_prn - a.y_sn), 0, 1)
    under = 1 - (1 - u) ** 2.2
    height = np.where(y < a.y_prn, tip * under, height)
    width = np.where(y < a.y_prn, (a.x_al * 0.62 + 1.5) * (0.45 + 0.55 * u), width)
    s = np.clip(ax / width, 0, 1.6) / 1.6
    cross = (0.5 + 0.5 * np.cos(np.pi * s)) ** 1.1
    root_fade = _smoothstep((a.y_n + 10 - y) / 8)
    dorsum = height * cross * root_fade * (y > a.y_sn - 0.5)
    # nostril pits under the lobule, either side of the columella
    pit = _gauss((ax - 0.42 * a.x_al) / (0.2 * a.x_al), (y - a.y_sn - 2.2) / 2.0)
    dorsum = dorsum * (1 - 0.38 * pit)
    # alae: lobes at the nose base with the alar crease around them
    ala_x, ala_y = a.x_al - 4.5, a.y_sn + 4.0
    r_ala = np.sqrt(((ax - ala_x) / 5.2) ** 2 + ((y - ala_y) / 5.8) ** 2)
    ala = (0.45 * tip + 2.0) * _gauss(r_ala ** 1.3 / 1.1)
    nose = np.maximum(dorsum, ala) + 0.15 * np.minimum(dorsum, ala)
    nose -= 1.3 * _gauss((r_ala - 1.2) / 0.28) * (ax > ala_x - 1)
    return nose


def _lips(x: np.ndarray, y: np.ndarray, a: Anatomy) -> np.ndarray:
    """Lip relief: philtrum, upper and lower vermilion rolling into the mouth hole, labiomental fold, dimples."""
    ax = np.abs(x)
    upper_border = upper_lip_contour(a, x)
    lower_border = lower_lip_contour(a, x)
    gap = mouth_gap(a, x)
    upper_inner, lower_inner = a.y_sto + gap, a.y_sto - gap
    envelope = _gauss((np.maximum(ax - 0.45 * a.x_ch, 0)) / (0.42 * a.x_ch))
    front_upper = 3.8 + a.lips
    # the two vermilions meet at the corners: equal front heights there keep the surface continuous
    front_lower = 3.0 + a.lips + 0.8 * _smoothstep((ax / a.x_ch - 0.7) / 0.3)
    roll = 3.5
    h = np.zeros_like(x)
    # upper lip skin: from subnasale forward-down to the vermilion border
    t_skin = np.clip((a.y_sn - y) / np.maximum(a.y_sn - upper_border, 1.0), 0, 1)
    h += np.where(y >= upper_border, front_upper * t_skin ** 1.4, 0.0)
    # upper vermilion: most forward at the border, rolling back to the inner contour
    t_up = np.clip((upper_border - y) / np.maximum(upper_border - upper_inner, 0.4), 0, 1)
    vermilion_up = front_upper + 0.9 * np.sin(np.pi * np.clip(t_up * 1.6, 0, 1)) - (roll + 0.9) * t_up ** 2.2
    h += np.where((y < upper_border) & (y >= a.y_sto), vermilion_up, 0.0)
    # lower vermilion: inner contour forward-down to the lower border
    t_lo = np.clip((y - lower_border) / np.maximum(lower_inner - lower_border, 0.4), 0, 1)
    vermilion_lo = front_lower + 1.2 * np.sin(np.pi * np.clip(t_lo * 1.5, 0, 1)) - (roll + 1.2) * t_lo ** 2.2
    h += np.where((y < a.y_sto) & (y >= lower_border), vermilion_lo, 0.0)
    # lower lip skin down to the labiomental fold
    t_fold = np.clip((lower_border - y) / np.maximum(lower_border - a.y_sl, 1.0), 0, 1)
    fold_depth = front_lower + 2.5
    h += np.where(y < lower_border, front_lower - fold_depth * np.sin(0.5 * np.pi * t_fold) ** 1.5
                  + (fold_depth - 0.5) * _smoothstep((y - a.y_sl) / (a.y_sl - a.y_pg) * -1.0), 0.0)
    h = h * envelope
    # philtrum columns and groove
    band = _smoothstep((a.y_sn - 1 - y) / 3) * _smoothstep((y - upper_border) / 2 + 0.3)
    h += band * (0.7 * _gauss((ax - 5.0) / 1.8) - 0.45 * _gauss(ax / 2.4))
    # commissure dimples lateral to the mouth corners
    h -= 1.4 * _gauss((ax - a.x_ch - 1.5) / 3.5, (y - a.y_sto) / 3.5)
    return h


def surface(frontal: np.ndarray, a: Anatomy) -> np.ndarray:
    """3D points of the face surface at frontal coordinates.

    frontal : (n, 2) (X arc mm, Y height mm). Returns (n, 3) float, mm.
    """
    x, y = frontal[:, 0], frontal[:, 1]
    width, depth = base_head(y, a)
    phi = ellipse_angle(np.abs(x), width, depth) * np.sign(x)
    h = relief(x, y, a)
    normal = np.column_stack([depth * np.sin(phi), width * np.cos(phi)])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    px = width * np.sin(phi) + h * normal[:, 0]
    pz = depth * np.cos(phi) + h * normal[:, 1]
    return np.column_stack([px, y, pz])


# -- identity warp and calibration ------------------------------------------------------------------------------

REFERENCE_POINTS = ("trichion", "glabella", "nasion", "pronasale", "subnasale", "labrale_superius", "stomion_superius",
                    "stomion_inferius", "labrale_inferius", "pogonion", "gnathion", "endocanthion", "exocanthion",
                    "alare", "cheilion", "zygion", "gonion")


def anatomical_points(a: Anatomy) -> dict[str, np.ndarray]:
    """Frontal (X, Y) of named anthropometric points of the left half (midline points have X = 0)."""
    xe, ye = eye_center(a)
    return {
        "trichion": np.array([0.0, a.y_tr]), "glabella": np.array([0.0, a.y_g]), "nasion": np.array([0.0, a.y_n]),
        "pronasale": np.array([0.0, a.y_prn]), "subnasale": np.array([0.0, a.y_sn]),
        "labrale_superius": np.array([0.0, a.y_ls]), "stomion_superius": np.array([0.0, a.y_sto + a.mouth_gap]),
        "stomion_inferius": np.array([0.0, a.y_sto - a.mouth_gap]), "labrale_inferius": np.array([0.0, a.y_li]),
        "pogonion": np.array([0.0, a.y_pg]), "gnathion": np.array([0.0, a.y_gn]),
        "endocanthion": np.array([a.x_en, 0.0]), "exocanthion": eye_contour(a, np.array([1.0]), True)[0],
        "alare": np.array([a.x_al, a.y_sn + 4.0]), "cheilion": np.array([a.x_ch, a.y_sto]),
        "zygion": np.array([X_ZYGION, -8.0]), "gonion": np.array([X_GONION, a.y_go]),
    }


def _measure(points: dict[str, np.ndarray]) -> dict[str, float]:
    """Anthropometric distances (mm) from 3D points of the left half (bilateral widths are 2 |x|)."""
    def dist(p, q):
        return float(np.linalg.norm(points[p] - points[q]))

    stomion = 0.5 * (points["stomion_superius"] + points["stomion_inferius"])
    return {
        "face_width": 2 * abs(points["zygion"][0]), "jaw_width": 2 * abs(points["gonion"][0]),
        "intercanthal_width": 2 * abs(points["endocanthion"][0]), "biocular_width": 2 * abs(points["exocanthion"][0]),
        "nose_width": 2 * abs(points["alare"][0]), "mouth_width": 2 * abs(points["cheilion"][0]),
        "forehead_height": dist("trichion", "nasion"), "nose_height": dist("nasion", "subnasale"),
        "nose_protrusion": dist("subnasale", "pronasale"),
        "upper_lip_height": float(np.linalg.norm(points["subnasale"] - stomion)),
        "upper_vermilion": float(np.linalg.norm(points["labrale_superius"] - stomion)),
        "lower_vermilion": float(np.linalg.norm(points["labrale_inferius"] - stomion)),
        "lower_face_height": float(np.linalg.norm(points["gnathion"] - stomion)),
        "face_height": dist("nasion", "gnathion"),
    }


def measure_points(points: dict[str, np.ndarray]) -> dict[str, float]:
    """Public form of the measurement rules; points: name -> (3,) mm (left-half names of REFERENCE_POINTS)."""
    return _measure(points)


def _points_3d(a: Anatomy, reference: Anatomy | None = None) -> dict[str, np.ndarray]:
    """3D anthropometric points of layout `a`; with a reference, where the reference's points land after the
    identity warp (the template vertices that carry those points)."""
    named = anatomical_points(reference or a)
    names = list(named)
    frontal = np.array([named[n] for n in names])
    if reference is not None:
        frontal = identity_frontal(frontal, reference, a)
    return dict(zip(names, surface(frontal, a)))


def calibrate(a: Anatomy, targets: dict[str, float], iterations: int = 4, reference: Anatomy | None = None) -> Anatomy:
    """Adjust the frontal layout so the 3D anthropometric distances match `targets` (fixed-point iteration)."""
    for _ in range(iterations):
        got = _measure(_points_3d(a, reference))
        r = {k: targets[k] / got[k] for k in targets if k in got and got[k] > 0}
        y_sn = a.y_n - (a.y_n - a.y_sn) * r.get("nose_height", 1)
        y_sto = y_sn - (a.y_sn - a.y_sto) * r.get("upper_lip_height", 1)
        y_gn = y_sto - (a.y_sto - a.y_gn) * r.get("lower_face_height", 1)
        lower = a.y_sto - a.y_gn
        a = replace(
            a, y_tr=a.y_n + (a.y_tr - a.y_n) * r.get("forehead_height", 1), y_sn=y_sn,
            y_prn=y_sn + (a.y_prn - a.y_sn), y_sto=y_sto, y_gn=y_gn,
            y_ls=y_sto + (a.y_ls - a.y_sto) * r.get("upper_vermilion", 1),
            y_li=y_sto - (a.y_sto - a.y_li) * r.get("lower_vermilion", 1),
            y_sl=y_sto - (a.y_sto - a.y_sl) / lower * (y_sto - y_gn),
            y_pg=y_gn + (a.y_pg - a.y_gn) / lower * (y_sto - y_gn),
            y_go=y_sto - (a.y_sto - a.y_go) / lower * (y_sto - y_gn),
            x_en=a.x_en * r.get("intercanthal_width", 1), x_ex=a.x_ex * r.get("biocular_width", 1),
            x_al=a.x_al * r.get("nose_width", 1), x_ch=a.x_ch * r.get("mouth_width", 1),
            width_scale=a.width_scale * r.get("face_width", 1) ** 1.5,
            jaw_scale=a.jaw_scale * r.get("jaw_width", 1) ** 1.5,
            nose_tip=a.nose_tip * r.get("nose_protrusion", 1),
        )
    return a


@lru_cache(maxsize=512)
def _anatomy_cached(key: tuple) -> Anatomy:
    measurements = dict(key)
    targets = {k: v for k, v in measurements.items() if k in _measure_names()}
    return calibrate(anatomy_from_measurements(measurements), targets, 5, reference_anatomy())


@lru_cache(maxsize=1)
def _measure_names() -> frozenset:
    return frozenset(_measure(_points_3d(anatomy_from_measurements(mean_measurements()))))


def anatomy_of(identity: Identity) -> Anatomy:
    """The calibrated frontal layout of an identity (its 3D landmark distances equal its measurements)."""
    mean = mean_measurements()
    if all(abs(identity.measurements[k] - mean[k]) < 1e-9 for k in mean):
        return reference_anatomy()
    return _anatomy_cached(tuple(sorted((k, round(float(v), 9)) for k, v in identity.measurements.items())))


@lru_cache(maxsize=1)
def reference_anatomy() -> Anatomy:
    """The layout of :func:`mean_identity`, on which the generic mesh is built."""
    measurements = mean_measurements()
    targets = {k: v for k, v in measurements.items() if k in _measure_names()}
    return calibrate(anatomy_from_measurements(measurements), targets)


def _band_maps(reference: Anatomy, target: Anatomy) -> list[tuple[float, float, PchipInterpolator]]:
    """(centre height, band half-width, |X| -> |X'|) monotone maps for the eye, nose and mouth bands."""
    far = X_SIDE + 60

    def pchip(ref, tgt):
        return PchipInterpolator(np.array([0.0, *ref, far]), np.array([0.0, *tgt, far]))

    r, t = reference, target
    return [
        (0.0, 13.0, pchip([r.x_en, r.x_ex], [t.x_en, t.x_ex])),
        (0.5 * (r.y_n + r.y_sn), 12.0, pchip([0.5 * r.x_en], [0.5 * t.x_en])),
        (r.y_sn + 3, 8.0, pchip([r.x_al], [t.x_al])),
        (r.y_sto, 12.0, pchip([r.x_ch], [t.x_ch])),
    ]


def identity_frontal(reference_frontal: np.ndarray, reference: Anatomy, target: Anatomy) -> np.ndarray:
    """Move reference frontal coordinates onto another anatomy with a smooth monotone warp.

    reference_frontal : (n, 2). Returns (n, 2). Landmarks of `reference` map exactly onto those of `target` (in
    their band); heights are warped by one monotone curve through the vertical landmarks.
    """
    x, y = reference_frontal[:, 0], reference_frontal[:, 1]
    y_new = PchipInterpolator(reference.vertical_knots()[::-1], target.vertical_knots()[::-1])(y)
    ax = np.abs(x)
    weights, mapped = [np.full_like(x, 0.02)], [ax]
    for centre, half, band_map in _band_maps(reference, target):
        weights.append(_gauss((y - centre) / half))
        mapped.append(band_map(ax))
    weights = np.array(weights)
    x_new = (weights * np.array(mapped)).sum(0) / weights.sum(0)
    return np.column_stack([np.sign(x) * x_new, y_new])


def detail_field(frontal: np.ndarray, seed: int | None, amplitude: float) -> np.ndarray:
    """Smooth random individual relief (mm) at frontal coordinates: a few low-frequency waves, (n, 2) -> (n,)."""
    if seed is None or amplitude == 0:
        return np.zeros(len(frontal))
    rng = np.random.default_rng(seed)
    k = 10
    wavelength = rng.uniform(35, 110, k)
    direction = rng.uniform(0, np.pi, k)
    phase = rng.uniform(0, 2 * np.pi, k)
    weight = rng.normal(size=k)
    waves = np.cos(2 * np.pi / wavelength[None] * (frontal[:, :1] * np.cos(direction)[None]
                                                     + frontal[:, 1:] * np.sin(direction)[None]) + phase[None])
    field_ = waves @ weight / np.sqrt(0.5 * (weight ** 2).sum())
    return amplitude * field_


def face_points(reference_frontal: np.ndarray, identity: Identity) -> tuple[np.ndarray, np.ndarray, Anatomy]:
    """Neutral 3D face of an identity at the template's reference frontal coordinates.

    reference_frontal : (n, 2). Returns ((n, 3) points mm, (n, 2) the identity's frontal coordinates, its Anatomy).
    """
    reference = reference_anatomy()
    target = anatomy_of(identity)
    frontal = identity_frontal(reference_frontal, reference, target)
    points = surface(frontal, target)
    if identity.detail_seed is not None and identity.detail_amplitude:
        detail = detail_field(frontal, identity.detail_seed, identity.detail_amplitude)
        normals = np.column_stack([np.sign(frontal[:, 0]) * np.sin(np.abs(frontal[:, 0]) / 80), np.zeros(len(frontal)),
                                   np.cos(frontal[:, 0] / 80)])
        points = points + detail[:, None] * normals
    return points, frontal, target
