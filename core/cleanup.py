"""Scan cleanup: steps that each map a Mesh to a new Mesh, and replayable pipelines of them.

Each step is a frozen dataclass whose fields are its typed parameters; field metadata gives a label, a unit and a
range (see :func:`step_parameters`), so a GUI can list the steps (:data:`STEP_TYPES`) and build forms for them.
``step.apply(mesh)`` is a pure function. A :class:`Pipeline` is a tuple of steps, saved as JSON
(:meth:`Pipeline.save` / :meth:`Pipeline.load`) and run by :func:`run_pipeline`, a generator yielding one
:class:`~core.progress.Progress` per step (cancel by not iterating further: a step itself is not interrupted).

Most steps call pymeshlab filters. Consecutive pymeshlab steps in a pipeline share one pymeshlab mesh, so the
conversion cost is paid once per run of such steps, not once per step (the default pipeline converts twice: around
``remove_spikes``). Steps done with numpy instead: keep-largest, spikes and crops (plain indexing), and duplicate
removal on a mesh with uv or vertex colours (pymeshlab merges by position only, which would close uv seams; without
uv and colours it is pymeshlab's own filter). Vertex colours and per-vertex uv (and the texture image) survive every step: pymeshlab carries
them through its filters (interpolated on new vertices); hole filling adds no vertices.
"""

from __future__ import annotations

import json
import typing
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import ClassVar

import numpy as np

from core.errors import MeshError, OmoteError
from core.jsonfile import read_json
from core.mesh import Mesh, unique_rows, weld_seams  # noqa: F401 (unique_rows: also imported from here)
from core.meshstats import boundary_loop_labels, edge_face_counts, face_components
from core.progress import Job, Progress, run
from core.safefile import write_text_atomic

PIPELINE_FORMAT = "omote-cleanup-pipeline"
PIPELINE_VERSION = 1

Vector3 = tuple[float, float, float]


class PipelineError(OmoteError):
    """A cleanup pipeline file or step parameter is invalid."""


def parameter(default, label: str, unit: str = "", minimum: float | None = None, maximum: float | None = None,
              choices: tuple[str, ...] | None = None, help: str = ""):
    """A step parameter: a dataclass field with the metadata a GUI needs to show and check it."""
    return field(default=default, metadata={"label": label, "unit": unit, "minimum": minimum, "maximum": maximum,
                                            "choices": choices, "help": help})


@dataclass(frozen=True)
class ParameterInfo:
    """What a GUI needs to show one step parameter. type: float, int, bool, str, Vector3 or Vector3 | None."""

    name: str
    type: object
    default: object
    label: str
    unit: str
    minimum: float | None
    maximum: float | None
    choices: tuple[str, ...] | None
    help: str


# ------------------------------------------------------------------------------------------------------------------
# step base classes


@dataclass(frozen=True)
class CleanupStep:
    """A cleanup step; subclasses define ``kind`` (the JSON name), ``label``, ``description`` and ``apply``."""

    kind: ClassVar[str] = ""
    label: ClassVar[str] = ""
    description: ClassVar[str] = ""

    def __post_init__(self) -> None:
        hints = typing.get_type_hints(type(self))
        for info in step_parameters(type(self)):
            value = _coerce(type(self).kind, info, getattr(self, info.name), hints[info.name])
            object.__setattr__(self, info.name, value)

    def apply(self, mesh: Mesh) -> Mesh:
        raise NotImplementedError

    def to_json(self) -> dict:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return {"step": self.kind, **{k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}}


@dataclass(frozen=True)
class MeshLabStep(CleanupStep):
    """A step done by pymeshlab filters on the current mesh of a MeshSet."""

    def apply(self, mesh: Mesh) -> Mesh:
        meshset = to_meshset(mesh)
        _run_meshlab(self, meshset)
        return from_meshset(meshset, mesh)

    def run_meshset(self, meshset) -> None:
        raise NotImplementedError

    def runs_in_meshset(self, mesh: Mesh) -> bool:
        """Whether this step on `mesh` (or a mesh with the same attributes) is done by :meth:`run_meshset`."""
        return True


def _run_meshlab(step: MeshLabStep, meshset, landmarks: dict | None = None) -> None:
    import pymeshlab

    try:
        step.run_meshset(meshset, landmarks) if getattr(step, "uses_landmarks", False) else step.run_meshset(meshset)
    except pymeshlab.PyMeshLabException as error:
        raise _step_error(step.kind, error) from None
    if meshset.current_mesh().face_number() == 0:
        raise MeshError(f"cleanup step {step.kind!r} removed every face; check its parameters")


def _step_error(kind: str, error: Exception) -> MeshError:
    """A pymeshlab failure of step `kind` as the user's MeshError, with what to do about a non-manifold mesh."""
    message = "; ".join(line.strip() for line in str(error).splitlines() if line.strip())
    if "manifold" in message.lower():
        message += "; add a 'repair_non_manifold' step before this one"
    return MeshError(f"cleanup step {kind!r}: {message}")


def _coerce(kind: str, info: ParameterInfo, value, hint) -> object:
    where = f"cleanup step {kind!r}, parameter {info.name!r}"
    optional = typing.get_origin(hint) in (typing.Union, __import__("types").UnionType) and type(None) in typing.get_args(hint)
    if optional:
        if value is None:
            return None
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    try:
        if hint is bool:
            if not isinstance(value, (bool, np.bool_)):
                raise TypeError("must be true or false")
            return bool(value)
        if hint is int:
            if isinstance(value, bool) or not float(value).is_integer():
                raise TypeError("must be a whole number")
            value = int(value)
        elif hint is float:
            if isinstance(value, bool):
                raise TypeError("must be a number")
            value = float(value)
            if not np.isfinite(value):
                raise TypeError("must be finite")
        elif hint is str:
            value = str(value)
            if info.choices and value not in info.choices:
                raise TypeError(f"must be one of {', '.join(info.choices)}")
            return value
        elif typing.get_origin(hint) is tuple:
            value = tuple(float(v) for v in value)
            if len(value) != 3 or not np.isfinite(value).all():
                raise TypeError("must be three finite numbers")
            return value
    except OverflowError:
        raise PipelineError(f"{where}: {_short(value)} is too large a number") from None
    except (TypeError, ValueError) as error:
        raise PipelineError(f"{where}: {_short(value)} {error}") from None
    if info.minimum is not None and value < info.minimum:
        raise PipelineError(f"{where}: {value} is below the minimum {info.minimum}")
    if info.maximum is not None and value > info.maximum:
        raise PipelineError(f"{where}: {value} is above the maximum {info.maximum}")
    return value


def _short(value) -> str:
    """`value` for an error line: its repr, cut to 60 characters (a 5000-digit number is not repeated whole)."""
    text = repr(value)
    return text if len(text) <= 60 else f"{text[:40]}... ({len(text)} characters)"


def step_parameters(step_type: type[CleanupStep]) -> list[ParameterInfo]:
    """The typed parameters of a step class, in declaration order, for forms and validation."""
    hints = typing.get_type_hints(step_type)
    return [
        ParameterInfo(f.name, hints[f.name], f.default if f.default is not MISSING else None, f.metadata.get("label", f.name),
                      f.metadata.get("unit", ""), f.metadata.get("minimum"), f.metadata.get("maximum"),
                      f.metadata.get("choices"), f.metadata.get("help", ""))
        for f in fields(step_type)
    ]


# ------------------------------------------------------------------------------------------------------------------
# Mesh <-> pymeshlab


def to_meshset(mesh: Mesh):
    """A pymeshlab MeshSet holding `mesh` (positions, triangles, per-vertex colours and uv, per-corner uv)."""
    import pymeshlab

    attributes = {}
    if mesh.colors is not None:
        rgba = mesh.colors if mesh.colors.shape[1] == 4 else np.c_[mesh.colors, np.full(mesh.n_vertices, 255, np.uint8)]
        attributes["v_color_matrix"] = rgba / 255.0
    if mesh.uv is not None:
        attributes["v_tex_coords_matrix"] = np.array(mesh.uv)
    if mesh.wedge_uv is not None:
        attributes["w_tex_coords_matrix"] = np.array(mesh.wedge_uv).reshape(-1, 2)
    meshset = pymeshlab.MeshSet()
    meshset.add_mesh(pymeshlab.Mesh(vertex_matrix=np.array(mesh.vertices),
                                    face_matrix=np.asarray(mesh.faces, dtype=np.int32), **attributes))
    return meshset


def from_meshset(meshset, like: Mesh, new_faces_from: int | None = None) -> Mesh:
    """The current mesh of `meshset` as a Mesh carrying the attributes `like` has (colours, uv, per-corner uv,
    texture, metadata). `new_faces_from`: faces from this index on were added by the filter (hole patches): their
    per-corner uv are taken from the per-vertex uv."""
    current = meshset.current_mesh()
    if not current.is_compact():
        current.compact()
    colors = uv = wedge_uv = None
    if like.colors is not None and current.has_vertex_color():
        colors = np.clip(np.round(current.vertex_color_matrix() * 255.0), 0, 255).astype(np.uint8)[:, : like.colors.shape[1]]
    if like.uv is not None and current.has_vertex_tex_coord():
        uv = current.vertex_tex_coord_matrix()
    faces = current.face_matrix()
    if like.wedge_uv is not None and uv is not None and current.has_wedge_tex_coord():
        wedge_uv = current.wedge_tex_coord_matrix().reshape(-1, 3, 2)
        if new_faces_from is not None and new_faces_from < len(faces):  # VCG leaves new faces' wedges undefined
            wedge_uv[new_faces_from:] = uv[faces[new_faces_from:]]
    return Mesh(current.vertex_matrix(), faces, uv=uv, colors=colors,
                texture=like.texture if uv is not None else None, metadata=dict(like.metadata), wedge_uv=wedge_uv)


def _submesh(mesh: Mesh, face_keep: np.ndarray, vertex_keep: np.ndarray | None = None, what: str = "") -> Mesh:
    """The faces selected by `face_keep` (m,) bool (and only faces whose vertices are all in `vertex_keep` (n,) bool,
    when given), with unreferenced vertices removed; attributes follow their vertices."""
    faces = np.asarray(mesh.faces)
    if vertex_keep is not None:
        face_keep = face_keep & vertex_keep[faces].all(axis=1)
    faces = faces[face_keep]
    if len(faces) == 0 and mesh.n_faces:
        raise MeshError(f"{what or 'the step'} removed every face; check its parameters")
    used = np.zeros(mesh.n_vertices, dtype=bool)
    used[faces.reshape(-1)] = True
    new_id = np.cumsum(used) - 1
    return Mesh(mesh.vertices[used], new_id[faces], uv=None if mesh.uv is None else mesh.uv[used],
                colors=None if mesh.colors is None else mesh.colors[used], texture=mesh.texture,
                metadata=dict(mesh.metadata), wedge_uv=None if mesh.wedge_uv is None else mesh.wedge_uv[face_keep])


# ------------------------------------------------------------------------------------------------------------------
# the steps


@dataclass(frozen=True)
class RemoveDuplicates(MeshLabStep):
    kind: ClassVar[str] = "remove_duplicates"
    label: ClassVar[str] = "Remove duplicate vertices and faces"
    description: ClassVar[str] = ("Merges vertices with exactly equal position (uv seams move to per-corner uv), then "
                                  "removes faces that repeat another face's vertices or use a vertex twice.")

    def runs_in_meshset(self, mesh: Mesh) -> bool:
        return mesh.uv is None and mesh.colors is None  # pymeshlab merges by position alone, dropping the uv

    def run_meshset(self, meshset) -> None:
        meshset.meshing_remove_duplicate_vertices()  # (VCG also deletes the faces that then use a vertex twice)
        meshset.meshing_remove_duplicate_faces()

    def apply(self, mesh: Mesh) -> Mesh:
        if self.runs_in_meshset(mesh):
            return super().apply(mesh)
        welded = weld_seams(mesh)
        faces = np.asarray(welded.faces)
        degenerate = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
        first_face, _ = unique_rows(np.sort(faces, axis=1))
        keep = np.zeros(len(faces), dtype=bool)
        keep[first_face] = True
        keep &= ~degenerate
        if keep.all():
            return welded
        wedge_uv = None if welded.wedge_uv is None else welded.wedge_uv[keep]
        return Mesh(welded.vertices, faces[keep], uv=welded.uv, colors=welded.colors, texture=welded.texture,
                    metadata=dict(welded.metadata), wedge_uv=wedge_uv)


@dataclass(frozen=True)
class RemoveUnreferencedVertices(MeshLabStep):
    kind: ClassVar[str] = "remove_unreferenced_vertices"
    label: ClassVar[str] = "Remove unreferenced vertices"
    description: ClassVar[str] = "Drops vertices that no face uses (stray points of the scanner)."

    def run_meshset(self, meshset) -> None:
        meshset.meshing_remove_unreferenced_vertices()


@dataclass(frozen=True)
class RemoveSmallPieces(MeshLabStep):
    kind: ClassVar[str] = "remove_small_pieces"
    label: ClassVar[str] = "Remove small pieces"
    description: ClassVar[str] = "Removes connected pieces smaller than a diameter and/or with fewer faces than a count."
    min_diameter_mm: float = parameter(40.0, "Smallest piece diameter kept", "mm", 0.0, 1000.0,
                                       help="pieces whose bounding-box diagonal is smaller are removed; 0 = off")
    min_faces: int = parameter(0, "Fewest faces a kept piece has", "faces", 0, 10_000_000, help="0 = off")

    def run_meshset(self, meshset) -> None:
        import pymeshlab

        if self.min_diameter_mm > 0:
            meshset.meshing_remove_connected_component_by_diameter(
                mincomponentdiag=pymeshlab.PureValue(self.min_diameter_mm), removeunref=True)
        if self.min_faces > 0:
            meshset.meshing_remove_connected_component_by_face_number(mincomponentsize=self.min_faces, removeunref=True)


@dataclass(frozen=True)
class KeepLargestPiece(CleanupStep):
    kind: ClassVar[str] = "keep_largest_piece"
    label: ClassVar[str] = "Keep the largest piece"
    description: ClassVar[str] = "Keeps only the connected piece with the largest area."

    def apply(self, mesh: Mesh) -> Mesh:
        n_pieces, label = face_components(np.asarray(mesh.faces), mesh.n_vertices)
        if n_pieces <= 1:
            return mesh
        tri = mesh.vertices[mesh.faces]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        largest = int(np.argmax(np.bincount(label, weights=area, minlength=n_pieces)))
        return _submesh(mesh, label == largest, what=self.kind)


@dataclass(frozen=True)
class RepairNonManifold(MeshLabStep):
    kind: ClassVar[str] = "repair_non_manifold"
    label: ClassVar[str] = "Repair non-manifold edges and vertices"
    description: ClassVar[str] = ("Edges shared by more than two faces: remove the smallest faces or split vertices; "
                                  "then vertices where two fans touch are split.")
    edge_method: str = parameter("remove faces", "Non-manifold edges", choices=("remove faces", "split vertices"))

    def run_meshset(self, meshset) -> None:
        method = {"remove faces": "Remove Faces", "split vertices": "Split Vertices"}[self.edge_method]
        meshset.meshing_repair_non_manifold_edges(method=method)
        meshset.meshing_repair_non_manifold_vertices(vertdispratio=0.0)


OPENING_LANDMARKS = ("eye_outer_left", "eye_outer_right", "eye_inner_left", "eye_inner_right", "mouth_corner_left",
                     "mouth_corner_right", "upper_lip_mid", "lower_lip_mid")  # landmarks at the template's openings


@dataclass(frozen=True)
class HoleInfo:
    """One boundary loop. edges: (k, 2) vertex ids; size_mm: bounding-box diagonal of its vertices; perimeter_mm."""

    edges: np.ndarray
    size_mm: float
    perimeter_mm: float
    low: np.ndarray
    high: np.ndarray


def boundary_holes(mesh: Mesh) -> list[HoleInfo]:
    """Every boundary loop of `mesh` (holes and outer borders), largest first."""
    faces = np.asarray(mesh.faces)
    edges, counts = edge_face_counts(faces, mesh.n_vertices)
    boundary = edges[counts == 1]
    n_loops, label = boundary_loop_labels(boundary, mesh.n_vertices)
    order = np.argsort(label, kind="stable")
    starts = np.searchsorted(label[order], np.arange(n_loops + 1))
    holes = []
    for loop in range(n_loops):
        loop_edges = boundary[order[starts[loop]:starts[loop + 1]]]
        points = mesh.vertices[np.unique(loop_edges)]
        low, high = points.min(axis=0), points.max(axis=0)
        perimeter = float(np.linalg.norm(mesh.vertices[loop_edges[:, 0]] - mesh.vertices[loop_edges[:, 1]], axis=1).sum())
        holes.append(HoleInfo(loop_edges, float(np.linalg.norm(high - low)), perimeter, low, high))
    return sorted(holes, key=lambda hole: -hole.size_mm)


@dataclass(frozen=True)
class CloseHoles(MeshLabStep):
    kind: ClassVar[str] = "close_holes"
    label: ClassVar[str] = "Close small holes"
    description: ClassVar[str] = ("Fills holes up to a size in mm (the diagonal of the box round the hole's border); "
                                  "larger openings (eyes, mouth, nostrils of a sculpted head, the outer border) stay "
                                  "open, and with landmarks so does any hole at the eyes or the mouth. Needs a "
                                  "two-manifold mesh.")
    max_size_mm: float = parameter(10.0, "Largest hole closed", "mm", 0.0, 10_000.0,
                                   help="holes whose border spans more (box diagonal) stay open")
    max_hole_edges: int = parameter(0, "Most border edges of a closed hole", "edges", 0, 100_000, help="0 = no limit")
    refine: bool = parameter(False, "Refine the patches", help="add vertices so the patch matches the surrounding edge length")
    uses_landmarks: ClassVar[bool] = True

    def chosen_holes(self, mesh: Mesh, landmarks: dict | None = None) -> list[HoleInfo]:
        """The holes this step closes on `mesh`."""
        openings = np.array([landmarks[name] for name in OPENING_LANDMARKS if name in (landmarks or {})],
                            dtype=np.float64).reshape(-1, 3)
        chosen = []
        for hole in boundary_holes(mesh):
            if hole.size_mm > self.max_size_mm or (self.max_hole_edges and len(hole.edges) > self.max_hole_edges):
                continue
            if len(openings) and np.any(np.all((openings >= hole.low - 5.0) & (openings <= hole.high + 5.0), axis=1)):
                continue  # a hole at an eye or the mouth: an opening the template has
            chosen.append(hole)
        return chosen

    def runs_in_meshset(self, mesh: Mesh) -> bool:
        return mesh.wedge_uv is None  # VCG leaves the new faces' per-corner uv undefined: set in apply

    def run_meshset(self, meshset, landmarks: dict | None = None) -> None:
        """Close the chosen holes of the MeshSet's current mesh: their border vertices get a custom attribute, the
        faces touching them are selected, and VCG closes the holes with a selected border face."""
        current = meshset.current_mesh()
        if not current.is_compact():
            current.compact()
        holes = self.chosen_holes(Mesh(current.vertex_matrix(), current.face_matrix()), landmarks)
        if not holes:
            return
        border = np.zeros(current.vertex_number())
        for hole in holes:
            border[hole.edges.reshape(-1)] = 1.0
        current.add_vertex_custom_scalar_attribute(border, "omote_hole_border")
        meshset.compute_selection_by_condition_per_vertex(condselect="omote_hole_border > 0.5")
        meshset.compute_selection_transfer_vertex_to_face(inclusive=False)  # faces touching a chosen border
        meshset.meshing_close_holes(maxholesize=max(len(hole.edges) for hole in holes) + 1, selected=True,
                                    selfintersection=False, refinehole=self.refine)
        meshset.set_selection_none()

    def apply(self, mesh: Mesh, landmarks: dict | None = None) -> Mesh:
        if not self.chosen_holes(mesh, landmarks):
            return mesh
        meshset = to_meshset(mesh)
        _run_meshlab(self, meshset, landmarks)
        return from_meshset(meshset, mesh, new_faces_from=mesh.n_faces)


@dataclass(frozen=True)
class RemoveSpikes(CleanupStep):
    kind: ClassVar[str] = "remove_spikes"
    label: ClassVar[str] = "Remove spikes"
    description: ClassVar[str] = ("Deletes vertices (and their faces) that stand out of the centre of their neighbours "
                                  "by more than a multiple of the neighbours' own spread: thin, few-face outliers. "
                                  "Scale-free, so large flat triangles and sharp rims are no spikes. The small holes "
                                  "left are filled by a later 'close_holes'.")
    max_ratio: float = parameter(3.0, "Spike height limit", "x neighbour spread", 0.5, 100.0,
                                 help="a vertex this many times farther from its neighbours' centre than they "
                                      "are from it (RMS) is a spike")
    iterations: int = parameter(3, "Passes", "", 1, 20)

    def spikes(self, mesh: Mesh) -> np.ndarray:
        """(n,) bool: the vertices one pass removes."""
        return self.spikes_and_centres(mesh)[0]

    def flattened(self, mesh: Mesh) -> Mesh:
        """`mesh` with its spikes moved to their neighbours' centre instead of removed (no holes, same vertices and
        faces): a view of the scan for rendering and picking, not a cleanup."""
        vertices = mesh.vertices
        for _ in range(self.iterations):
            spikes, centres = self.spikes_and_centres(mesh.with_vertices(vertices))
            if not spikes.any():
                break
            vertices = vertices.copy()
            vertices[spikes] = centres[spikes]
        return mesh if vertices is mesh.vertices else mesh.with_vertices(vertices)

    def spikes_and_centres(self, mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
        """((n,) bool: the vertices one pass removes, (n, 3): each vertex's neighbours' centre)."""
        faces = np.asarray(mesh.faces)
        edges, _ = edge_face_counts(faces, mesh.n_vertices)
        ends = np.concatenate([edges[:, 0], edges[:, 1]])
        others = np.concatenate([edges[:, 1], edges[:, 0]])
        degree = np.bincount(ends, minlength=mesh.n_vertices).astype(np.float64)
        has = degree >= 3  # fewer neighbours: a fan too small to tell
        safe = np.maximum(degree, 1.0)[:, None]
        neighbour_mean = np.stack([np.bincount(ends, weights=mesh.vertices[others, axis], minlength=mesh.n_vertices)
                                   for axis in range(3)], axis=1) / safe
        square_sum = np.bincount(ends, weights=(mesh.vertices[others] ** 2).sum(axis=1), minlength=mesh.n_vertices)
        spread = np.sqrt(np.maximum(square_sum / safe[:, 0] - (neighbour_mean ** 2).sum(axis=1), 0.0))
        offset = np.linalg.norm(mesh.vertices - neighbour_mean, axis=1)
        return has & (offset > self.max_ratio * spread), neighbour_mean

    def apply(self, mesh: Mesh) -> Mesh:
        for _ in range(self.iterations):
            spikes = self.spikes(mesh)
            if not spikes.any():
                break
            mesh = _submesh(mesh, np.ones(mesh.n_faces, dtype=bool), vertex_keep=~spikes, what=self.kind)
        return mesh


@dataclass(frozen=True)
class TaubinSmooth(MeshLabStep):
    kind: ClassVar[str] = "taubin_smooth"
    label: ClassVar[str] = "Taubin smoothing"
    description: ClassVar[str] = "Smooths noise without shrinking the surface (alternating lambda / mu Laplacian steps)."
    lambda_: float = parameter(0.5, "Lambda", "", 0.0, 1.0)
    mu: float = parameter(-0.53, "Mu", "", -1.0, 0.0)
    iterations: int = parameter(10, "Iterations", "", 1, 1000)

    def run_meshset(self, meshset) -> None:
        meshset.apply_coord_taubin_smoothing(lambda_=self.lambda_, mu=self.mu, stepsmoothnum=self.iterations)


@dataclass(frozen=True)
class Decimate(MeshLabStep):
    kind: ClassVar[str] = "decimate"
    label: ClassVar[str] = "Decimate (quadric edge collapse)"
    description: ClassVar[str] = "Reduces the mesh to a target face count; a mesh already at or below it is unchanged."
    target_faces: int = parameter(200_000, "Target faces", "faces", 100, 50_000_000)
    preserve_boundary: bool = parameter(True, "Preserve borders")

    def run_meshset(self, meshset) -> None:
        if meshset.current_mesh().face_number() > self.target_faces:
            meshset.meshing_decimation_quadric_edge_collapse(
                targetfacenum=self.target_faces, preserveboundary=self.preserve_boundary, preservenormal=True,
                optimalplacement=True, autoclean=True)


@dataclass(frozen=True)
class IsotropicRemesh(MeshLabStep):
    kind: ClassVar[str] = "isotropic_remesh"
    label: ClassVar[str] = "Isotropic remeshing"
    description: ClassVar[str] = "Remeshes to nearly equilateral triangles of a target edge length."
    target_edge_mm: float = parameter(1.0, "Target edge length", "mm", 0.01, 100.0)
    iterations: int = parameter(5, "Iterations", "", 1, 100)

    def predicted_faces(self, area_mm2: float) -> int:
        """About how many triangles the remeshed surface of `area_mm2` has: its area over that of an equilateral
        triangle of the target edge length."""
        return int(np.ceil(area_mm2 / (np.sqrt(3.0) / 4.0 * self.target_edge_mm ** 2)))

    def check_size(self, area_mm2: float) -> None:
        """MeshError, before any work, when remeshing a surface of `area_mm2` would make more triangles than a mesh
        file may hold (:data:`core.io.DEFAULT_LIMITS`): a tiny target length cannot grow the mesh without bound."""
        from core.io import DEFAULT_LIMITS

        limit = DEFAULT_LIMITS.max_faces
        predicted = self.predicted_faces(area_mm2)
        if predicted > limit:
            smallest = self.target_edge_mm * np.sqrt(predicted / limit)
            raise MeshError(f"cleanup step {self.kind!r}: a target edge length of {self.target_edge_mm:g} mm would "
                            f"make about {predicted:,} triangles of this {area_mm2:,.0f} mm^2 surface, over the limit "
                            f"of {limit:,}; use a target edge length of at least {smallest:.3g} mm")

    def run_meshset(self, meshset) -> None:
        import pymeshlab

        self.check_size(float(meshset.get_geometric_measures()["surface_area"]))
        meshset.meshing_isotropic_explicit_remeshing(iterations=self.iterations,
                                                     targetlen=pymeshlab.PureValue(self.target_edge_mm))


@dataclass(frozen=True)
class CropBox(CleanupStep):
    kind: ClassVar[str] = "crop_box"
    label: ClassVar[str] = "Crop to a box"
    description: ClassVar[str] = "Keeps the faces whose three vertices lie inside an axis-aligned box."
    minimum: Vector3 = parameter((-150.0, -150.0, -150.0), "Box minimum corner", "mm")
    maximum: Vector3 = parameter((150.0, 150.0, 150.0), "Box maximum corner", "mm")

    def apply(self, mesh: Mesh) -> Mesh:
        inside = np.all((mesh.vertices >= np.array(self.minimum)) & (mesh.vertices <= np.array(self.maximum)), axis=1)
        return _submesh(mesh, np.ones(mesh.n_faces, dtype=bool), vertex_keep=inside, what=self.kind)


@dataclass(frozen=True)
class CropSphere(CleanupStep):
    kind: ClassVar[str] = "crop_sphere"
    label: ClassVar[str] = "Crop to a sphere"
    description: ClassVar[str] = ("Keeps the faces within a radius of a centre; with no centre, around the estimated "
                                  "nose tip (core.io.nose_tip_estimate).")
    radius_mm: float = parameter(110.0, "Radius", "mm", 1.0, 10_000.0)
    center: Vector3 | None = parameter(None, "Centre (empty: nose tip)", "mm")

    def apply(self, mesh: Mesh) -> Mesh:
        from core.io import nose_tip_estimate

        center = nose_tip_estimate(mesh) if self.center is None else np.array(self.center)
        inside = np.linalg.norm(mesh.vertices - center, axis=1) <= self.radius_mm
        return _submesh(mesh, np.ones(mesh.n_faces, dtype=bool), vertex_keep=inside, what=self.kind)


@dataclass(frozen=True)
class CropPlane(CleanupStep):
    kind: ClassVar[str] = "crop_plane"
    label: ClassVar[str] = "Cut by a plane"
    description: ClassVar[str] = ("Keeps the faces on the side of the plane its normal points to (e.g. a horizontal "
                                  "plane under the chin with normal +y cuts off neck and shoulders).")
    point: Vector3 = parameter((0.0, -100.0, 0.0), "Point on the plane", "mm")
    normal: Vector3 = parameter((0.0, 1.0, 0.0), "Normal (kept side)")

    def __post_init__(self) -> None:
        super().__post_init__()
        if np.linalg.norm(self.normal) == 0:
            raise PipelineError(f"cleanup step {self.kind!r}: the plane normal must not be zero")

    def apply(self, mesh: Mesh) -> Mesh:
        keep = (mesh.vertices - np.array(self.point)) @ np.array(self.normal) >= 0
        return _submesh(mesh, np.ones(mesh.n_faces, dtype=bool), vertex_keep=keep, what=self.kind)


@dataclass(frozen=True)
class CropToHead(CleanupStep):
    kind: ClassVar[str] = "crop_to_head"
    label: ClassVar[str] = "Crop to the head"
    description: ClassVar[str] = ("Cuts off the neck, shoulders and a bust's base with a plane below the chin, and "
                                  "whatever lies behind the ears with a plane behind the nose tip. The face's frame "
                                  "comes from the landmarks when the scan has them (chin, nose tip, glabella, outer "
                                  "eye corners), else from landmarks detected on the scan (core.landmarks, MediaPipe "
                                  "on rendered views; a few seconds), else from the chin and nose tip given here, "
                                  "else it is estimated (core.io.rough_face_pose, nose_tip_estimate: a frontal face "
                                  "scan; give the up direction for a bust, whose shoulders mislead the estimate).")
    below_chin_mm: float = parameter(15.0, "Keep below the chin", "mm", 0.0, 500.0)
    behind_nose_tip_mm: float = parameter(150.0, "Keep behind the nose tip", "mm", 10.0, 1000.0,
                                          help="the ears are about 100 mm behind the nose tip")
    chin: Vector3 | None = parameter(None, "Chin (empty: landmarks or estimate)", "mm")
    nose_tip: Vector3 | None = parameter(None, "Nose tip (empty: landmarks or estimate)", "mm")
    up: Vector3 | None = parameter(None, "Up direction (empty: landmarks or estimate)", "",
                                   help="e.g. 0, 1, 0 for a scanner that writes y up; helps the estimate on a bust")
    detect: bool = parameter(True, "Detect the landmarks", help="when the scan has none and no chin or nose tip is "
                                                                "given: find the face on rendered views (MediaPipe)")
    uses_landmarks: ClassVar[bool] = True

    def face_frame(self, mesh: Mesh, landmarks: dict | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(chin (3,), nose tip (3,), rotation (3, 3)): rows x (the subject's left), y up, z out of the face."""
        from core.io import nose_tip_estimate, rough_face_pose

        landmarks = dict(landmarks or {})
        frame_names = ("chin", "glabella", "eye_outer_left", "eye_outer_right")
        if (self.detect and self.chin is None and self.nose_tip is None
                and not all(k in landmarks for k in frame_names)):
            from core.landmarks import DetectionError, detect_landmarks

            try:
                landmarks = {**detect_landmarks(mesh).landmarks(), **landmarks}
            except DetectionError:
                pass  # no face found: the estimate below
        rotation = None
        if all(k in landmarks for k in frame_names):
            x_axis = np.asarray(landmarks["eye_outer_left"], float) - np.asarray(landmarks["eye_outer_right"], float)
            up = np.asarray(landmarks["glabella"], float) - np.asarray(landmarks["chin"], float)
            depth = np.cross(x_axis, up)
            if np.linalg.norm(depth) > 1e-9:
                depth /= np.linalg.norm(depth)
                x_axis /= np.linalg.norm(x_axis)
                rotation = np.stack([x_axis, np.cross(depth, x_axis), depth])
        if rotation is None:
            rotation = rough_face_pose(mesh, up_hint=None if self.up is None else np.array(self.up))[:3, :3]
        nose = self.nose_tip if self.nose_tip is not None else landmarks.get("nose_tip")
        nose = nose_tip_estimate(mesh) if nose is None else np.asarray(nose, dtype=np.float64)
        chin = self.chin if self.chin is not None else landmarks.get("chin")
        chin = nose - 72.0 * rotation[1] if chin is None else np.asarray(chin, dtype=np.float64)  # the template's
        return chin, nose, rotation

    def apply(self, mesh: Mesh, landmarks: dict | None = None) -> Mesh:
        chin, nose, rotation = self.face_frame(mesh, landmarks)
        keep = ((mesh.vertices - chin) @ rotation[1] >= -self.below_chin_mm) & \
               ((mesh.vertices - nose) @ rotation[2] >= -self.behind_nose_tip_mm)
        return _submesh(mesh, np.ones(mesh.n_faces, dtype=bool), vertex_keep=keep, what=self.kind)


@dataclass(frozen=True)
class RecomputeNormals(MeshLabStep):
    kind: ClassVar[str] = "recompute_normals"
    label: ClassVar[str] = "Recompute normals"
    description: ClassVar[str] = ("Orients the faces of each piece coherently, keeping the orientation most of the "
                                  "area had, so vertex normals (Mesh.vertex_normals) are consistent.")

    def runs_in_meshset(self, mesh: Mesh) -> bool:
        return mesh.wedge_uv is None  # VCG flips a face's corners but not its per-corner uv: fixed in apply

    def apply(self, mesh: Mesh) -> Mesh:
        result = super().apply(mesh)
        if mesh.wedge_uv is None or result.wedge_uv is None:
            return result
        before, after = np.asarray(mesh.faces), np.asarray(result.faces)
        if (len(before) != len(after) or result.n_vertices != mesh.n_vertices
                or not np.array_equal(np.sort(before, axis=1), np.sort(after, axis=1))):
            raise RuntimeError("recompute_normals changed the faces, not only their orientation")
        corner = np.argmax(after[:, :, None] == before[:, None, :], axis=2)  # (m, 3): the input corner of each
        wedge_uv = np.take_along_axis(mesh.wedge_uv, corner[:, :, None], axis=1)
        return Mesh(mesh.vertices, after, uv=mesh.uv, colors=mesh.colors, texture=mesh.texture,
                    metadata=dict(result.metadata), wedge_uv=wedge_uv)  # (the vertices are the input's)

    def run_meshset(self, meshset) -> None:
        n_faces = meshset.current_mesh().face_number()
        sample = np.linspace(0, n_faces - 1, min(n_faces, 20_000)).astype(np.int64)  # enough to tell the majority
        before = _area_normals(meshset, sample)
        meshset.meshing_re_orient_faces_coherently()
        if meshset.current_mesh().face_number() == n_faces and float(np.sum(_area_normals(meshset, sample) * before)) < 0:
            meshset.meshing_invert_face_orientation(forceflip=True)


def _area_normals(meshset, sample: np.ndarray) -> np.ndarray:
    """(k, 3) area-weighted normals of the faces `sample` (k,) of the current mesh (face order is kept by the
    orientation filters, so the same ids can be compared before and after)."""
    current = meshset.current_mesh()
    tri = current.vertex_matrix()[current.face_matrix()[sample]]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


STEP_TYPES: dict[str, type[CleanupStep]] = {
    step.kind: step
    for step in (RemoveDuplicates, RemoveUnreferencedVertices, RemoveSmallPieces, KeepLargestPiece, RepairNonManifold,
                 RemoveSpikes, CloseHoles, TaubinSmooth, Decimate, IsotropicRemesh, CropBox, CropSphere, CropPlane,
                 CropToHead, RecomputeNormals)
}


# ------------------------------------------------------------------------------------------------------------------
# pipelines


@dataclass(frozen=True)
class Pipeline:
    """An ordered tuple of cleanup steps."""

    steps: tuple[CleanupStep, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "steps", tuple(self.steps))
        for step in self.steps:
            if not isinstance(step, CleanupStep):
                raise PipelineError(f"a pipeline holds cleanup steps, got {type(step).__name__}")

    def to_json(self) -> dict:
        return {"format": PIPELINE_FORMAT, "version": PIPELINE_VERSION, "steps": [s.to_json() for s in self.steps]}

    @classmethod
    def from_json(cls, spec: object, source: str = "pipeline") -> "Pipeline":
        if not isinstance(spec, dict) or spec.get("format") != PIPELINE_FORMAT:
            raise PipelineError(f"{source}: not an Omote cleanup pipeline (format must be {PIPELINE_FORMAT!r})")
        if spec.get("version") != PIPELINE_VERSION:
            raise PipelineError(f"{source}: pipeline version {spec.get('version')!r} is not supported "
                                f"(this Omote reads version {PIPELINE_VERSION})")
        entries = spec.get("steps")
        if not isinstance(entries, list):
            raise PipelineError(f"{source}: 'steps' must be a list")
        steps = []
        for number, entry in enumerate(entries, start=1):
            if not isinstance(entry, dict) or not isinstance(entry.get("step"), str) or entry["step"] not in STEP_TYPES:
                name = entry.get("step") if isinstance(entry, dict) else entry
                raise PipelineError(f"{source}: step {number} {name!r} is not a cleanup step; known: {', '.join(STEP_TYPES)}")
            step_type = STEP_TYPES[entry["step"]]
            known = {info.name for info in step_parameters(step_type)}
            unknown = sorted(set(entry) - known - {"step"})
            if unknown:
                raise PipelineError(f"{source}: step {number} ({entry['step']}) has unknown parameters {unknown}; "
                                    f"it takes {sorted(known)}")
            try:
                steps.append(step_type(**{k: v for k, v in entry.items() if k != "step"}))
            except PipelineError as error:
                raise PipelineError(f"{source}: step {number}: {error}") from None
        return cls(tuple(steps))

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        write_text_atomic(path, json.dumps(self.to_json(), indent=2) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Pipeline":
        path = Path(path)
        return cls.from_json(read_json(path, "pipeline file", PipelineError), source=str(path))


def default_pipeline() -> Pipeline:
    """The cleanup used when none is given: topology fixes, small islands, spikes, small holes, normals. Every step
    is safe on a clean scan (one piece, no holes: nothing changes but the face orientation); smoothing is not in it
    (it moves the surface, and texture seams with it) and neither is a crop (add ``crop_to_head`` for a bust)."""
    return Pipeline((
        RemoveDuplicates(),
        RemoveUnreferencedVertices(),
        RemoveSpikes(),  # before the small pieces and the repair: deleting spikes leaves fragments, touching fans
        RemoveSmallPieces(min_diameter_mm=40.0),
        RepairNonManifold(),
        CloseHoles(),
        RecomputeNormals(),
    ))


def apply_step(step: CleanupStep, mesh: Mesh, landmarks: dict | None = None) -> Mesh:
    """`step` applied to `mesh`, given the scan's landmarks when the step uses them."""
    return step.apply(mesh, landmarks) if getattr(step, "uses_landmarks", False) else step.apply(mesh)


def run_pipeline(mesh: Mesh, pipeline: Pipeline, landmarks: dict | None = None,
                 on_step: typing.Callable[[CleanupStep, Mesh, Mesh], None] | None = None) -> Job[Mesh]:
    """Run the steps in order; yields Progress(fraction done, step label) before each step, returns the result.

    landmarks : {name: (3,) mm} of the scan (template landmark names), optional: ``close_holes`` keeps the holes at
        the eyes and the mouth open, ``crop_to_head`` takes the face's frame from them.
    on_step : called as ``on_step(step, before, after)`` after each step (then every step's result is made a Mesh,
        which costs a conversion per pymeshlab step; consecutive pymeshlab steps still share one MeshSet).

    Stopping iteration between steps cancels the run; the input mesh is never modified.
    """
    steps = pipeline.steps
    meshset = None  # shared by consecutive pymeshlab steps
    current = like = mesh  # current: the latest result (None while only the MeshSet has it); like: its attributes
    for number, step in enumerate(steps):
        yield Progress(number / max(len(steps), 1), f"{step.label} ({number + 1}/{len(steps)})")
        before = current
        if isinstance(step, MeshLabStep) and step.runs_in_meshset(like):
            if meshset is None:
                meshset = to_meshset(current)
            _run_meshlab(step, meshset, landmarks)
            current = None
            if on_step is not None:
                current = from_meshset(meshset, like)
                on_step(step, before, current)
            continue
        if current is None:
            current = from_meshset(meshset, like)
        meshset = None
        current = like = apply_step(step, current, landmarks)
        if on_step is not None:
            on_step(step, before, current)
    if current is None:
        current = from_meshset(meshset, like)
    yield Progress(1.0, "cleanup done")
    return current


def clean(mesh: Mesh, pipeline: Pipeline | None = None, landmarks: dict | None = None) -> Mesh:
    """`mesh` cleaned by `pipeline` (the :func:`default_pipeline` when None)."""
    return run(run_pipeline(mesh, pipeline or default_pipeline(), landmarks))
