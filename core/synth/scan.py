"""Simulated raw range scans of template-topology faces, with their ground truth.

A simulated scan is what a structured-light or laser scanner would hand over before any cleanup: a mesh with its
own topology and density, in a random rigid pose and a chosen unit, with sensor noise, spikes, holes and pieces
that are not the face. Because it is made from a known template-topology face, every fitting step can be scored
against the truth.

How a scan is made (:func:`synthesize_scan`):

1. Two orthographic virtual cameras look at the face from the subject's left and right (yaw +-35 degrees,
   12 degrees above the eyes, looking down). Each renders a range image by exact z-buffer rasterisation of the
   face's triangles (vectorised: every pixel centre inside a triangle's bounding box is tested with barycentric
   coordinates, the nearest hit is kept). The pixel pitch is chosen so that the two images hold about
   ``target_vertices`` samples (0.5-0.7 mm on a face).
2. Each camera keeps the samples on its own side of the face (plus a ``seam_overlap_mm`` band), so the result is
   one mesh made of two range sheets that overlap along the midline -- as scanners deliver them before merging.
   Each range image is triangulated on its pixel grid (two triangles per 2 x 2 block) except across depth jumps.
3. Holes appear where the cameras do not see (under the nose and the chin, inside the nostrils and the mouth) and,
   unless ``clean``, where scanners typically fail: bands along the brows (hair), patches under the nose and under
   the chin, and a few random dropout patches.
4. Unless ``clean``: Gaussian noise along each camera ray, spikes (samples thrown 5-20 mm along the ray), a
   neck/shoulder sheet below the face, a noisy hair cap above it, and 2-5 small stray islands beside it.
5. A random rigid pose (rotation up to ``max_rotation_deg`` about a random axis, translation up to
   ``max_translation_mm``) and a unit (mm, cm or m) are applied to the scan and to the truth alike.

The truth (:class:`SimulatedScan`, written by :func:`write_scan_truth`) is in the scan's frame and unit: the
template-topology vertices, the template's landmarks, the unit and the pose.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from core.errors import OmoteError
from core.io.units import UNIT_SCALES
from core.jsonfile import read_json
from core.mesh import Mesh
from core.safefile import write_text_atomic
from core.template import Template

# scan coordinate = UNIT_SCALE[unit] * millimetres (the inverse of core.io.units.UNIT_SCALES, mm per unit)
UNIT_SCALE = {unit: 1.0 / mm for unit, mm in UNIT_SCALES.items()}
TRUTH_FORMAT = "omote-scan-truth"
TRUTH_VERSION = 1


@dataclass(frozen=True)
class ScanOptions:
    """What the virtual scanner does. Lengths in millimetres, angles in degrees."""

    target_vertices: int = 110_000  # range samples over both cameras, before holes and extra pieces
    camera_yaw_deg: float = 35.0
    camera_pitch_deg: float = 12.0  # cameras above the face looking down: shadows under the nose and chin
    seam_overlap_mm: float = 4.0
    depth_jump_pixels: float = 6.0  # no triangle across a depth step larger than this many pixel pitches
    noise_sigma_mm: float = 0.15
    spikes: int = 300
    spike_range_mm: tuple[float, float] = (5.0, 20.0)
    holes: bool = True  # brows, under the nose, under the chin, random dropout
    random_dropouts: int = 3
    extra_pieces: bool = True  # neck and shoulders, hair cap, stray islands
    islands: tuple[int, int] = (2, 5)
    max_rotation_deg: float = 25.0
    max_translation_mm: float = 100.0

    def cleaned(self) -> "ScanOptions":
        """The same scanner without noise, spikes, dropout holes or extra pieces (pose and unit are kept)."""
        return replace(self, noise_sigma_mm=0.0, spikes=0, holes=False, extra_pieces=False)


@dataclass(frozen=True, eq=False)
class SimulatedScan:
    """A simulated raw scan and its ground truth, all in the scan's frame and unit.

    mesh : the scan (its own topology).
    truth_vertices : (N, 3) float, the template-topology face in the scan's frame and unit.
    landmarks : template landmark name -> (3,) float position in the scan's frame and unit.
    unit : "mm", "cm" or "m".
    pose : (4, 4) float, maps template-frame millimetres to scan coordinates: ``x_scan = pose @ [x_mm, 1]``
        (``pose[:3, :3] = scale * R`` with R a rotation, ``scale = UNIT_SCALE[unit]``).
    rotation : (3, 3) float R; translation_mm : (3,) float t; ``x_scan = scale * (R x_mm + t)``.
    source_faces : (n_scan,) int, the template triangle each scan vertex was sampled from, -1 for extra pieces.
    spikes : (k,) int, scan vertices thrown along their ray.
    pixel_pitch_mm : the range images' pixel pitch.
    """

    mesh: Mesh
    truth_vertices: np.ndarray
    landmarks: dict[str, np.ndarray]
    unit: str
    pose: np.ndarray
    rotation: np.ndarray
    translation_mm: np.ndarray
    source_faces: np.ndarray
    spikes: np.ndarray
    pixel_pitch_mm: float
    seed: int
    clean: bool
    template_name: str


# -- cameras and range images ----------------------------------------------------------------------------------------


def camera_rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """(3, 3) rotation whose rows are the camera's right, up and toward-camera axes in the face frame.

    A camera at yaw > 0 sits on the subject's left (x > 0); pitch > 0 puts it above, looking down.
    """
    yaw, pitch = np.radians(yaw_deg), np.radians(pitch_deg)
    toward = np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
    right = np.cross([0.0, 1.0, 0.0], toward)
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(toward, right), toward])


@dataclass(frozen=True)
class RangeImage:
    """The first surface hit of every pixel of an orthographic camera.

    face : (h, w) int, the hit triangle, -1 where the ray misses.
    barycentric : (h, w, 3) float, the hit's barycentric coordinates in that triangle.
    depth : (h, w) float, millimetres toward the camera (NaN where the ray misses).
    """

    face: np.ndarray
    barycentric: np.ndarray
    depth: np.ndarray


def rasterize(vertices: np.ndarray, faces: np.ndarray, rotation: np.ndarray, pitch: float) -> RangeImage:
    """Z-buffer range image of a triangle mesh seen by an orthographic camera.

    vertices : (n, 3) float mm; faces : (m, 3) int; rotation : (3, 3) camera axes (rows: right, up, toward camera);
    pitch : pixel size in mm. Pixel (row i, column j) has its centre at camera (u, v) = (u0 + (j + 0.5) pitch,
    v0 + (i + 0.5) pitch) where (u0, v0) is the mesh's lower-left corner in the camera plane.
    """
    camera = np.asarray(vertices, dtype=np.float64) @ rotation.T
    origin = camera[:, :2].min(axis=0)
    width, height = (np.ceil((camera[:, :2].max(axis=0) - origin) / pitch).astype(int) + 1).tolist()
    grid = (camera[:, :2] - origin) / pitch - 0.5  # pixel-centre coordinates
    triangles = grid[faces]  # (m, 3, 2)
    low = np.ceil(triangles.min(axis=1)).astype(np.int64)
    high = np.floor(triangles.max(axis=1)).astype(np.int64)
    span = np.clip(high - low + 1, 0, None)
    counts = span[:, 0] * span[:, 1]
    triangle = np.repeat(np.arange(len(faces)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    column = low[triangle, 0] + local % span[triangle, 0]
    row = low[triangle, 1] + local // span[triangle, 0]
    a, b, c = (triangles[triangle, k] for k in range(3))
    denominator = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    ok = np.abs(denominator) > 1e-12
    safe = np.where(ok, denominator, 1.0)
    w0 = ((b[:, 1] - c[:, 1]) * (column - c[:, 0]) + (c[:, 0] - b[:, 0]) * (row - c[:, 1])) / safe
    w1 = ((c[:, 1] - a[:, 1]) * (column - c[:, 0]) + (a[:, 0] - c[:, 0]) * (row - c[:, 1])) / safe
    w2 = 1.0 - w0 - w1
    inside = ok & (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
    triangle, row, column = triangle[inside], row[inside], column[inside]
    weights = np.stack([w0[inside], w1[inside], w2[inside]], axis=1)
    depth = np.einsum("ij,ij->i", weights, camera[faces[triangle], 2])
    pixel = row * width + column
    order = np.lexsort((-depth, pixel))
    first = order[np.r_[True, pixel[order][1:] != pixel[order][:-1]]]
    face_image = np.full(height * width, -1, dtype=np.int64)
    bary_image = np.zeros((height * width, 3))
    depth_image = np.full(height * width, np.nan)
    face_image[pixel[first]] = triangle[first]
    bary_image[pixel[first]] = weights[first]
    depth_image[pixel[first]] = depth[first]
    return RangeImage(face_image.reshape(height, width), bary_image.reshape(height, width, 3),
                      depth_image.reshape(height, width))


def grid_triangles(valid: np.ndarray, depth: np.ndarray, max_jump: float) -> np.ndarray:
    """Triangles over a range grid: two per 2 x 2 block of valid pixels, none across a depth step > max_jump.

    valid : (h, w) bool; depth : (h, w) float. Returns (m, 3) int indices into the row-major pixel order, wound
    counter-clockwise as seen from the camera.
    """
    height, width = valid.shape
    ids = np.arange(height * width).reshape(height, width)
    corners = [ids[:-1, :-1], ids[:-1, 1:], ids[1:, :-1], ids[1:, 1:]]  # a, b (right), c (up), d
    flat_valid, flat_depth = valid.ravel(), np.nan_to_num(depth.ravel())
    triangles = []
    for tri in ((corners[0], corners[1], corners[2]), (corners[1], corners[3], corners[2])):
        stacked = np.stack([t.ravel() for t in tri], axis=1)
        good = flat_valid[stacked].all(axis=1)
        values = flat_depth[stacked]
        good &= (values.max(axis=1) - values.min(axis=1)) <= max_jump
        triangles.append(stacked[good])
    return np.concatenate(triangles)


def _pixel_pitch(vertices: np.ndarray, faces: np.ndarray, rotations: list[np.ndarray], target: int) -> float:
    """Pitch (mm) giving about `target` samples over all cameras: projected front-facing area / target."""
    triangles = vertices[faces]
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]) / 2.0
    side = np.sign(triangles[:, :, 0].mean(axis=1) - np.median(vertices[:, 0]))
    area = 0.0
    for k, rotation in enumerate(rotations):
        facing = normals @ rotation[2]
        mine = side == (1 if k == 0 else -1)
        area += np.clip(facing[mine], 0, None).sum() + 0.5 * np.clip(facing[side == 0], 0, None).sum()
    return float(np.sqrt(max(area, 1e-6) / max(target, 1)))


# -- holes and extra pieces ------------------------------------------------------------------------------------------


def _polyline_points(points: np.ndarray, step: float) -> np.ndarray:
    """Points every `step` mm along a polyline, (k, 3)."""
    out = [points[:1]]
    for p, q in zip(points[:-1], points[1:]):
        n = max(int(np.ceil(np.linalg.norm(q - p) / step)), 1)
        out.append(p + (q - p) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


@dataclass(frozen=True)
class Dropouts:
    """Where a scanner loses samples: bands along the brows (hair), spheres (under the nose, random patches),
    and downward-facing skin under the chin.

    bands : [(points (k, 3), half-width)]; spheres : [(centre (3,), radius)]; chin : (3,) position or None.
    """

    bands: tuple
    spheres: tuple
    chin: np.ndarray | None


def plan_dropouts(vertices: np.ndarray, template: Template, generator: np.random.Generator,
                  random_patches: int) -> Dropouts:
    """Random dropout regions for one scan of the face `vertices` (N, 3) mm, from the template's brow lines and
    ``subnasale`` / ``chin`` landmarks where it has them, plus `random_patches` spheres on random vertices."""
    bands = []
    for name in ("brow_left", "brow_right"):
        line = template.feature_lines.get(name)
        if line is None:
            continue
        points = _polyline_points(vertices[line.vertex_array()], 1.0)
        start = int(generator.uniform(0.0, 0.4) * len(points))
        stop = max(int(generator.uniform(0.7, 1.0) * len(points)), start + 2)
        bands.append((points[start:stop], float(generator.uniform(2.5, 4.5))))
    spheres = []
    if "subnasale" in template.landmarks:
        centre = vertices[template.landmarks["subnasale"]] + [0.0, -2.0, -3.0]
        spheres.append((centre, float(generator.uniform(4.0, 7.0))))
    for vertex in generator.choice(len(vertices), size=random_patches, replace=False):
        spheres.append((vertices[vertex], float(generator.uniform(3.0, 8.0))))
    chin = vertices[template.landmarks["chin"]] if "chin" in template.landmarks else None
    return Dropouts(tuple(bands), tuple(spheres), chin)


def dropout_mask(surface: np.ndarray, normals: np.ndarray, dropouts: Dropouts) -> np.ndarray:
    """True for the samples lost to `dropouts`. surface, normals : (k, 3) sample positions (mm) and normals."""
    from scipy.spatial import cKDTree

    lost = np.zeros(len(surface), dtype=bool)
    for points, half_width in dropouts.bands:
        distance, _ = cKDTree(points).query(surface, distance_upper_bound=half_width)
        lost |= np.isfinite(distance)
    for centre, radius in dropouts.spheres:
        lost |= np.linalg.norm(surface - centre, axis=1) < radius
    if dropouts.chin is not None:
        chin = dropouts.chin
        lost |= (surface[:, 1] < chin[1] - 3.0) & (normals[:, 1] < -0.45) & (surface[:, 2] > chin[2] - 70.0)
    return lost


def grid_sheet(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A parametric (h, w, 3) grid of points as a triangle mesh: (h*w, 3) vertices, (m, 3) faces."""
    height, width, _ = points.shape
    valid = np.ones((height, width), dtype=bool)
    faces = grid_triangles(valid, np.zeros((height, width)), np.inf)
    return points.reshape(-1, 3), faces


def extra_pieces(vertices: np.ndarray, generator: np.random.Generator, islands: tuple[int, int]) -> list[tuple]:
    """Pieces of a raw scan that are not the face: neck and shoulders below, a hair cap above, stray islands.

    vertices : (N, 3) the face (template frame, mm). Returns [(name, vertices (k, 3), faces (m, 3))]; none of them
    touches the face (each is a separate connected component).
    """
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    centre = (low + high) / 2.0
    width, depth = high[0] - low[0], high[2] - low[2]
    pieces = []
    # neck: a front half-cylinder under the face; shoulders: a wide elliptic sheet under the neck
    angle = np.radians(np.linspace(-95, 95, 90))
    radius = 0.32 * width
    heights = np.linspace(low[1] - 8.0, low[1] - 70.0, 32)
    axis_z = centre[2] - 0.15 * depth
    neck = np.stack(np.broadcast_arrays(radius * np.sin(angle)[None, :] + centre[0], heights[:, None],
                                        radius * np.cos(angle)[None, :] + axis_z), axis=-1)
    neck = neck + generator.normal(0.0, 0.3, neck.shape)
    pieces.append(("neck", *grid_sheet(neck)))
    # shoulders: a sheet sloping down and out from under the neck, elliptic (flatter front to back)
    angle = np.radians(np.linspace(-100, 100, 120))
    reach = np.linspace(0.0, 1.0, 30)[:, None]
    half_width = radius + reach * (1.15 * width - radius)
    shoulders = np.stack(np.broadcast_arrays(half_width * np.sin(angle)[None, :] + centre[0],
                                             low[1] - 80.0 - 55.0 * reach ** 1.5 + 0.0 * angle[None, :],
                                             (radius + reach * (0.3 * width - radius * 0.5)) * np.cos(angle)[None, :]
                                             + axis_z), axis=-1)
    shoulders = shoulders + generator.normal(0.0, 0.4, shoulders.shape)
    pieces.append(("shoulders", *grid_sheet(shoulders)))
    # hair: a noisy spherical cap floating above the top of the face
    polar = np.radians(np.linspace(0.0, 65.0, 40))
    azimuth = np.radians(np.linspace(-120.0, 120.0, 110))
    cap_radius = 0.55 * width
    # the rim (polar 65 degrees) sits 4 mm above the face's top, so the cap never covers the face itself
    cap_centre = np.array([centre[0], high[1] + 4.0 - cap_radius * np.cos(polar[-1]), centre[2] - 0.2 * depth])
    cap = np.stack(np.broadcast_arrays(cap_radius * np.sin(polar)[:, None] * np.sin(azimuth)[None, :],
                                       cap_radius * np.cos(polar)[:, None] + 0.0 * azimuth[None, :],
                                       cap_radius * np.sin(polar)[:, None] * np.cos(azimuth)[None, :]), axis=-1)
    cap = cap + cap_centre + generator.normal(0.0, 1.5, cap.shape)
    pieces.append(("hair", *grid_sheet(cap)))
    # stray islands beside the face (a noisy ear, a hand, dust)
    for k in range(int(generator.integers(islands[0], islands[1] + 1))):
        side = 1.0 if k % 2 == 0 else -1.0
        radius = generator.uniform(4.0, 10.0)
        where = np.array([centre[0] + side * (0.5 * width + generator.uniform(12.0, 35.0)),
                          generator.uniform(low[1] + 0.3 * (high[1] - low[1]), high[1] - 0.2 * (high[1] - low[1])),
                          generator.uniform(low[2], centre[2])])
        u, v = np.meshgrid(np.linspace(-radius, radius, 12), np.linspace(-radius, radius, 12))
        disc = np.stack([np.zeros_like(u) + side * 0.3 * (u ** 2 + v ** 2) / radius, v, u], axis=-1) + where
        disc = disc + generator.normal(0.0, 0.8, disc.shape)
        pieces.append((f"island{k}", *grid_sheet(disc)))
    return pieces


# -- pose ------------------------------------------------------------------------------------------------------------


def random_pose(generator: np.random.Generator, max_rotation_deg: float, max_translation_mm: float):
    """A rotation about a random axis by up to `max_rotation_deg` and a translation of up to
    `max_translation_mm` per axis. Returns (R (3, 3), t (3,))."""
    from scipy.spatial.transform import Rotation

    axis = generator.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(generator.uniform(0.0, max_rotation_deg))
    rotation = Rotation.from_rotvec(axis * angle).as_matrix()
    translation = generator.uniform(-max_translation_mm, max_translation_mm, size=3)
    return rotation, translation


def unit_for_seed(seed: int) -> str:
    """The unit of a simulated scan whose unit is not given: seeds 0, 1, 2, 3, ... give mm, cm, m, mm, ... (the
    pose and noise stay random by seed), so a few seeds try every unit."""
    return tuple(UNIT_SCALE)[int(seed) % len(UNIT_SCALE)]


def pose_matrix(rotation: np.ndarray, translation_mm: np.ndarray, unit: str) -> np.ndarray:
    """(4, 4) map from template-frame mm to scan coordinates in `unit`."""
    scale = UNIT_SCALE[unit]
    pose = np.eye(4)
    pose[:3, :3] = scale * rotation
    pose[:3, 3] = scale * np.asarray(translation_mm)
    return pose


# -- the scan --------------------------------------------------------------------------------------------------------


def synthesize_scan(
    vertices: np.ndarray,
    template: Template,
    seed: int = 0,
    unit: str = "mm",
    clean: bool = False,
    options: ScanOptions | None = None,
) -> SimulatedScan:
    """A simulated raw scan of a template-topology face.

    vertices : (N, 3) float, the face in the template's topology and frame, millimetres (not modified).
    template : supplies the triangles, landmarks and brow lines.
    seed : everything random (pose, noise, holes, pieces) follows from it.
    unit : the scan's unit, "mm", "cm" or "m".
    clean : no noise, spikes, dropout holes or extra pieces (``options.cleaned()``).
    """
    if unit not in UNIT_SCALE:
        raise OmoteError(f"unknown scan unit {unit!r}; use one of {', '.join(UNIT_SCALE)}")
    face = template.check_shape(vertices, "the face to scan").copy()
    options = options or ScanOptions()
    if clean:
        options = options.cleaned()
    if options.target_vertices < 1000:
        raise OmoteError(f"target_vertices must be at least 1000, got {options.target_vertices}")
    generator = np.random.default_rng(int(seed))
    faces = template.faces
    face_mesh = Mesh(face, faces)
    normals = face_mesh.face_normals()
    rotations = [camera_rotation(+options.camera_yaw_deg, options.camera_pitch_deg),
                 camera_rotation(-options.camera_yaw_deg, options.camera_pitch_deg)]
    pitch = _pixel_pitch(face, faces, rotations, options.target_vertices)
    mid_x = float(np.median(face[:, 0]))
    dropouts = plan_dropouts(face, template, generator, options.random_dropouts) if options.holes else None
    positions, rays, source, triangles = [], [], [], []
    count = 0
    for k, rotation in enumerate(rotations):
        image = rasterize(face, faces, rotation, pitch)
        hit = image.face >= 0
        surface = np.einsum("hwk,hwkj->hwj", image.barycentric, face[faces[np.maximum(image.face, 0)]])
        side = 1.0 if k == 0 else -1.0
        keep = hit & (side * (surface[..., 0] - mid_x) > -options.seam_overlap_mm / 2.0)
        if dropouts is not None:
            flat = np.flatnonzero(keep)
            lost = dropout_mask(surface.reshape(-1, 3)[flat], normals[image.face.ravel()[flat]], dropouts)
            keep.ravel()[flat[lost]] = False
        pixel_triangles = grid_triangles(keep, image.depth, options.depth_jump_pixels * pitch)
        used = np.zeros(keep.size, dtype=bool)
        used[pixel_triangles.ravel()] = True
        new_index = np.cumsum(used) - 1
        selected = np.flatnonzero(used)
        positions.append(surface.reshape(-1, 3)[selected])
        rays.append(np.broadcast_to(rotation[2], (len(selected), 3)))
        source.append(image.face.ravel()[selected])
        triangles.append(new_index[pixel_triangles] + count)
        count += len(selected)
    positions, rays = np.concatenate(positions), np.concatenate(rays)
    source, triangles = np.concatenate(source), np.concatenate(triangles)
    if options.noise_sigma_mm > 0:
        positions = positions + rays * generator.normal(0.0, options.noise_sigma_mm, (len(positions), 1))
    spikes = np.zeros(0, dtype=np.int64)
    if options.spikes > 0:
        spikes = np.sort(generator.choice(len(positions), size=min(options.spikes, len(positions)), replace=False))
        throw = generator.uniform(*options.spike_range_mm, size=len(spikes)) * generator.choice([-1.0, 1.0], len(spikes))
        positions[spikes] += rays[spikes] * throw[:, None]
    if options.extra_pieces:
        for _, piece_vertices, piece_faces in extra_pieces(face, generator, options.islands):
            triangles = np.concatenate([triangles, piece_faces + len(positions)])
            positions = np.concatenate([positions, piece_vertices])
            source = np.concatenate([source, np.full(len(piece_vertices), -1, dtype=np.int64)])
    rotation, translation = random_pose(generator, options.max_rotation_deg, options.max_translation_mm)
    pose = pose_matrix(rotation, translation, unit)

    def place(points: np.ndarray) -> np.ndarray:
        return points @ pose[:3, :3].T + pose[:3, 3]

    truth = place(face)
    return SimulatedScan(
        mesh=Mesh(place(positions), triangles, metadata={"unit": unit}),  # recorded in the PLY it is written to
        truth_vertices=truth,
        landmarks={name: truth[vertex] for name, vertex in template.landmarks.items()},
        unit=unit,
        pose=pose,
        rotation=rotation,
        translation_mm=translation,
        source_faces=source,
        spikes=spikes,
        pixel_pitch_mm=pitch,
        seed=int(seed),
        clean=bool(clean),
        template_name=template.name,
    )


# -- the truth file --------------------------------------------------------------------------------------------------


def truth_json(scan: SimulatedScan) -> dict:
    """The ground truth of a scan as a JSON-able dict (scan frame and unit)."""
    return {
        "format": TRUTH_FORMAT,
        "version": TRUTH_VERSION,
        "unit": scan.unit,
        "template": scan.template_name,
        "seed": scan.seed,
        "clean": scan.clean,
        "pixel_pitch_mm": scan.pixel_pitch_mm,
        "pose": scan.pose.tolist(),
        "rotation": scan.rotation.tolist(),
        "translation_mm": scan.translation_mm.tolist(),
        "scale": UNIT_SCALE[scan.unit],
        "landmarks": {name: position.tolist() for name, position in scan.landmarks.items()},
        "vertices": scan.truth_vertices.tolist(),
        "spikes": scan.spikes.tolist(),
    }


def write_scan_truth(path: str | Path, scan: SimulatedScan) -> Path:
    """Write the truth JSON of `scan` to `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(truth_json(scan)))
    return path


@dataclass(frozen=True, eq=False)
class ScanTruth:
    """A truth file read back: vertices (N, 3), landmarks name -> (3,), unit, pose (4, 4), and the rest as read."""

    vertices: np.ndarray
    landmarks: dict[str, np.ndarray]
    unit: str
    pose: np.ndarray
    spec: dict


def read_scan_truth(path: str | Path) -> ScanTruth:
    """Read a truth JSON written by :func:`write_scan_truth`, with clear errors on bad files."""
    path = Path(path)
    spec = read_json(path, "truth file")
    if not isinstance(spec, dict) or spec.get("format") != TRUTH_FORMAT:
        raise OmoteError(f"{path}: not an Omote scan truth file (format must be {TRUTH_FORMAT!r})")
    try:
        vertices = np.asarray(spec["vertices"], dtype=np.float64)
        pose = np.asarray(spec["pose"], dtype=np.float64)
        landmarks = {str(k): np.asarray(v, dtype=np.float64) for k, v in spec["landmarks"].items()}
        unit = str(spec["unit"])
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise OmoteError(f"{path}: malformed truth file ({error})") from None
    if vertices.ndim != 2 or vertices.shape[1] != 3 or pose.shape != (4, 4) or unit not in UNIT_SCALE:
        raise OmoteError(f"{path}: malformed truth file (vertices {vertices.shape}, pose {pose.shape}, unit {unit!r})")
    return ScanTruth(vertices, landmarks, unit, pose, spec)


def write_scan_manifest(folder: str | Path, count: int, seed: int = 0, options: ScanOptions | None = None,
                        template: Template | None = None) -> Path:
    """Simulated raw scans of `template`'s face (default: the default template), seeds `seed`, `seed` + 1, ...,
    written to `folder` as ``scan_<k>.ply`` with their truth files, and ``manifest.csv`` listing them (subject
    ``s<k>``, posture neutral, and a ``landmarks`` column naming each truth file): the input of ``omote batch``."""
    from core.io import write_mesh
    from core.template import load_template

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    template = template if template is not None else load_template("default")
    rows = ["subject,posture,file,landmarks"]
    for k in range(count):
        scan = synthesize_scan(template.vertices, template, seed=seed + k, unit=unit_for_seed(seed + k), options=options)
        write_mesh(folder / f"scan_{k}.ply", scan.mesh)
        write_scan_truth(folder / f"scan_{k}.truth.json", scan)
        rows.append(f"s{k},neutral,scan_{k}.ply,scan_{k}.truth.json")
    write_text_atomic(folder / "manifest.csv", "\n".join(rows) + "\n")
    return folder / "manifest.csv"
