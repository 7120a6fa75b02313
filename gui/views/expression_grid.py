"""ExpressionGrid: the neutral and eight postures in a 3x3 grid of linked views in ONE render window.

One QtInteractor with ``shape=(3, 3)`` and ``link_views()``: one camera drives all nine viewports, and a camera turn
costs one render of one window (nine separate QtInteractors cost nine contexts, nine swaps; see
benchmarks/render_grid.py). The actors are built once per topology; new shapes only replace the points (and
normals) of the existing PolyData, new colours only the scalars, so an estimate update never re-adds actors.

Level of detail: while the user drags the camera each viewport shows a decimated copy of its face (vtkDecimatePro
only removes vertices, so the coarse mesh's vertices are a subset of the template's and follow every shape update by
indexing); when the interaction ends the full-resolution faces come back. ``lod=False`` turns that off.

Colouring (``set_colouring``): "plain", "texture" (the input's texture, when it has one), or per-vertex scalars
(displacement from the neutral, error against the true posture) through ONE lookup table and one scalar bar shared by
all viewports, so equal colours mean equal millimetres in every view.

Optionally a second copy per viewport shows a reference shape (the true posture) to the right of the estimate.

The QtInteractor and its nine viewports are made on first use (``plotter``; the first ``set_shapes``): start-up builds
the Estimate panel as a hidden tab, and until then a plain white widget stands in for it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pyvista as pv
from pyvistaqt import QtInteractor
from PySide6.QtWidgets import QHBoxLayout, QWidget
from vtkmodules.vtkCommonDataModel import vtkPointLocator
from vtkmodules.vtkFiltersCore import vtkDecimatePro  # (``import vtk`` loads every VTK module: ~1 s at startup)

from core.database import POSTURES
from core.template import Template
from gui.views.colour_bar import ColourBar
from gui.views.face_props import FaceProps
from gui.views.mesh_view import LazyPlotter, enable_fxaa, smooth_texture
from gui.views.scan_display import vertex_normals

FACE_COLOUR = (0.87, 0.75, 0.62)
REFERENCE_COLOUR = (0.65, 0.72, 0.82)
COLOURINGS = ("plain", "texture", "scalars")



def _vtk_faces(faces: np.ndarray) -> np.ndarray:
    return np.column_stack([np.full(len(faces), 3, dtype=np.int64), faces]).ravel()


class _Lod:
    """A decimated copy of the topology whose vertices are a subset of the full mesh's (by index)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, target_faces: int) -> None:
        reduction = 1.0 - min(1.0, target_faces / max(len(faces), 1))
        full = pv.PolyData(np.asarray(vertices, dtype=np.float64), _vtk_faces(faces))
        decimate = vtkDecimatePro()
        decimate.SetInputData(full)
        decimate.SetTargetReduction(reduction)
        decimate.PreserveTopologyOn()
        decimate.BoundaryVertexDeletionOff()
        decimate.SplittingOff()
        decimate.Update()
        coarse = pv.wrap(decimate.GetOutput())
        # DecimatePro deletes vertices and never moves the others: find each kept vertex's index.
        locator = vtkPointLocator()
        locator.SetDataSet(full)
        locator.BuildLocator()
        self.indices = np.array([locator.FindClosestPoint(p) for p in np.asarray(coarse.points)], dtype=np.int64)
        self.faces = np.asarray(coarse.regular_faces, dtype=np.int64)


class ExpressionGrid(LazyPlotter, QWidget):
    """Nine linked viewports, one per posture (neutral first, in the canonical order)."""

    def __init__(self, parent: QWidget | None = None, lod: bool = True, lod_faces: int = 2500,
                 fxaa: bool = True) -> None:
        super().__init__(parent)
        self._fxaa = bool(fxaa)
        layout = QHBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.setSpacing(0)
        # the QtInteractor and its nine viewports are made on first use (`plotter`): ~0.2 s of the UI thread that
        # start-up need not spend on a hidden tab; until then a plain widget of its background colour stands in
        self._add_placeholder(layout, "white", stretch=1)
        self.colour_bar = ColourBar(self)  # one titled bar for all nine viewports, outside the grid
        self.colour_bar.setVisible(False)
        layout.addWidget(self.colour_bar)
        self.postures: tuple[str, ...] = POSTURES
        self.lod_enabled = lod
        self.lod_faces = lod_faces
        self._faces: np.ndarray | None = None
        self._meshes: list[pv.PolyData] = []
        self._actors: list = []
        self._coarse_meshes: list[pv.PolyData] = []
        self._coarse_actors: list = []
        self._reference_meshes: list[pv.PolyData] = []
        self._reference_actors: list = []
        self._labels: list = []
        self._reference_labels: list = []  # "true <posture>" above the reference, when shown
        self._template: Template | None = None  # its feature lines place the eyes and mouth props
        self._props: list[FaceProps] = []
        self._reference_props: list[FaceProps] = []
        self._lod: _Lod | None = None
        self._shapes: dict[str, np.ndarray] = {}
        self._references: dict[str, np.ndarray] = {}
        self._reference_normals: dict[str, np.ndarray] = {}
        self._show_references = False
        self._interacting = False
        self.colouring = "plain"
        self.lookup_table = pv.LookupTable(cmap="viridis")
        self.lookup_table.scalar_range = (0.0, 1.0)
        self._texture: pv.Texture | None = None
        self._uv: np.ndarray | None = None
        self._colours: np.ndarray | None = None  # (N, 3) uint8 per-vertex colours (a photograph's), for "texture"
        self._camera_set = False

    def _make_plotter(self) -> QtInteractor:
        """The one QtInteractor with the nine linked viewports, their corner labels and props."""
        # No multisampling: on software OpenGL 4x MSAA costs about 3x the frame time; FXAA smooths edges for less.
        plotter = QtInteractor(self, shape=(3, 3), border=True, border_color="lightgray", multi_samples=0)
        plotter.ren_win.SetMultiSamples(0)
        if self._fxaa:  # (set_interacting turns it off during a drag: only where it is on)
            self._fxaa = enable_fxaa(plotter, all_renderers=True)
        plotter.set_background("white")
        for row in range(3):
            for col in range(3):
                plotter.subplot(row, col)
                label = plotter.add_text("", position="upper_left", font_size=9, color="black")
                label.SetMinimumFontSize(8)  # corner text that does not fit at the minimum is dropped
                label.SetMaximumFontSize(13)
                self._labels.append(label)
                truth = plotter.add_text("", position="upper_right", font_size=9, color="#2f4f7f")
                truth.SetMinimumFontSize(8)
                truth.SetMaximumFontSize(13)
                self._reference_labels.append(truth)
        self._props = [FaceProps(renderer) for renderer in plotter.renderers]
        self._reference_props = [FaceProps(renderer) for renderer in plotter.renderers]
        plotter.link_views()
        interactor = plotter.iren.interactor
        interactor.AddObserver("StartInteractionEvent", self._on_interaction_started)
        interactor.AddObserver("EndInteractionEvent", self._on_interaction_ended)
        return plotter

    def _render(self) -> None:
        """Render the grid when its plotter exists (nothing drawn yet: nothing to render)."""
        if self._plotter is not None and not self._closed:
            self._plotter.render()

    # -- topology and shapes ---------------------------------------------------------------------------------------

    @property
    def n_vertices(self) -> int:
        return 0 if not self._meshes else int(self._meshes[0].n_points)

    def meshes(self) -> list[pv.PolyData]:
        """The nine full-resolution PolyData on screen (viewport order)."""
        return list(self._meshes)

    def set_topology(self, faces: np.ndarray, vertices: np.ndarray) -> None:
        """Build the nine actors (and their coarse and reference twins) once for this triangle list."""
        faces = np.asarray(faces, dtype=np.int64)
        if self._faces is not None and np.array_equal(faces, self._faces) and self.n_vertices == len(vertices):
            return
        self._remove_actors()
        self._faces = faces
        vertices = np.asarray(vertices, dtype=np.float64)
        self._lod = _Lod(vertices, faces, self.lod_faces) if self.lod_enabled and len(faces) > 2 * self.lod_faces else None
        normals = vertex_normals(vertices, faces)
        for k in range(9):
            self.plotter.subplot(k // 3, k % 3)
            mesh = pv.PolyData(vertices.copy(), _vtk_faces(faces))
            mesh.point_data["normals"] = normals
            mesh.point_data.active_normals_name = "normals"
            mesh.point_data["scalars"] = np.zeros(len(vertices), dtype=np.float32)
            actor = self.plotter.add_mesh(mesh, color=FACE_COLOUR, scalars="scalars", cmap="viridis",
                                          show_scalar_bar=False, reset_camera=False, name=f"face{k}", render=False)
            self._style(actor)
            self._meshes.append(mesh)
            self._actors.append(actor)
            reference = pv.PolyData(vertices.copy(), _vtk_faces(faces))
            reference.point_data["normals"] = normals
            reference.point_data.active_normals_name = "normals"
            ref_actor = self.plotter.add_mesh(reference, color=REFERENCE_COLOUR, reset_camera=False, name=f"true{k}", render=False)
            self._style(ref_actor)
            ref_actor.SetVisibility(False)
            self._reference_meshes.append(reference)
            self._reference_actors.append(ref_actor)
            if self._lod is not None:
                coarse = pv.PolyData(vertices[self._lod.indices].copy(), _vtk_faces(self._lod.faces))
                coarse.point_data["normals"] = normals[self._lod.indices]
                coarse.point_data.active_normals_name = "normals"
                coarse.point_data["scalars"] = np.zeros(coarse.n_points, dtype=np.float32)
                coarse_actor = self.plotter.add_mesh(coarse, color=FACE_COLOUR, scalars="scalars", cmap="viridis",
                                                     show_scalar_bar=False, reset_camera=False, name=f"coarse{k}", render=False)
                self._style(coarse_actor)
                coarse_actor.SetVisibility(False)
                self._coarse_meshes.append(coarse)
                self._coarse_actors.append(coarse_actor)
        for actor in self._actors + self._coarse_actors:
            actor.mapper.lookup_table = self.lookup_table
            actor.mapper.SetScalarVisibility(False)
        self._camera_set = False

    @staticmethod
    def _style(actor) -> None:
        prop = actor.prop
        prop.interpolation = "gouraud"
        prop.ambient, prop.diffuse, prop.specular, prop.specular_power = 0.15, 0.8, 0.15, 20

    def _remove_actors(self) -> None:
        for actor in self._actors + self._coarse_actors + self._reference_actors:
            for renderer in self.plotter.renderers:
                renderer.remove_actor(actor, render=False)
        self._meshes, self._actors = [], []
        self._coarse_meshes, self._coarse_actors = [], []
        self._reference_meshes, self._reference_actors = [], []

    def set_shapes(self, shapes: Mapping[str, np.ndarray], faces: np.ndarray | None = None,
                   labels: Mapping[str, str] | None = None, render: bool = True,
                   normals: Mapping[str, np.ndarray] | None = None, template: Template | None = None) -> None:
        """Show posture -> (N, 3) shapes. Postures go in the canonical order; missing ones leave a blank viewport.

        normals : optional posture -> (N, 3) vertex normals (e.g. computed by a worker with `vertex_normals`).
        template : the shapes' template (kept for later calls): eyeballs and a mouth interior are drawn behind its
            openings (core.face_props).
        """
        if template is not None:
            self._template = template if template.n_vertices == len(shapes[next(iter(shapes))]) else None
        postures = [p for p in POSTURES if p in shapes]
        first = np.asarray(shapes[postures[0]], dtype=np.float64)
        if faces is not None:
            self.set_topology(faces, first)
        elif self._faces is None:
            raise ValueError("the first set_shapes call needs the faces")
        self.postures = tuple(postures)
        self._shapes = {p: np.asarray(shapes[p], dtype=np.float64) for p in postures}
        for k in range(9):
            visible = k < len(postures)
            if visible:
                posture = postures[k]
                vertices = self._shapes[posture]
                given = None if normals is None else normals.get(posture)
                normals_k = vertex_normals(vertices, self._faces) if given is None else np.asarray(given, np.float32)
                mesh = self._meshes[k]
                mesh.points = vertices
                mesh.point_data["normals"] = normals_k
                if self._lod is not None:
                    coarse = self._coarse_meshes[k]
                    coarse.points = vertices[self._lod.indices]
                    coarse.point_data["normals"] = normals_k[self._lod.indices]
                text = (labels or {}).get(posture, posture.replace("_", " "))
                self._labels[k].SetText(2, text)
                self._props[k].update(vertices, self._template)
            else:
                self._labels[k].SetText(2, "")
                self._props[k].update(None, None)
            self._actors[k].SetVisibility(visible and not self._interacting_with_lod())
            if self._coarse_actors:
                self._coarse_actors[k].SetVisibility(visible and self._interacting_with_lod())
        self._update_references()
        if not self._camera_set:
            self.reset_camera()
        if render:
            self.plotter.render()

    def shapes(self) -> dict[str, np.ndarray]:
        return {p: s.copy() for p, s in self._shapes.items()}

    # -- references (the true postures side by side) --------------------------------------------------------------

    def set_references(self, shapes: Mapping[str, np.ndarray] | None, render: bool = True) -> None:
        """True shapes to show beside the estimates (posture -> (N, 3)); None removes them."""
        shapes = {} if shapes is None else {p: np.asarray(s, dtype=np.float64) for p, s in shapes.items()}
        if shapes.keys() == self._references.keys() and all(np.array_equal(shapes[p], self._references[p])
                                                            for p in shapes):
            return
        self._references = shapes
        self._reference_normals = {}
        self._update_references()
        if render:
            self._render()

    def show_references(self, visible: bool) -> None:
        self._show_references = bool(visible)
        self._update_references()
        self.reset_camera()
        self._render()

    def _update_references(self) -> None:
        if not self._reference_meshes:
            return
        offset = None
        for k in range(9):
            posture = self.postures[k] if k < len(self.postures) else None
            reference = self._references.get(posture) if posture else None
            show = self._show_references and reference is not None
            if show:
                if offset is None:
                    shape = self._shapes[posture]
                    offset = np.array([1.1 * (shape[:, 0].max() - shape[:, 0].min()), 0.0, 0.0])
                if posture not in self._reference_normals:
                    self._reference_normals[posture] = vertex_normals(reference, self._faces)
                self._reference_meshes[k].points = reference + offset
                self._reference_meshes[k].point_data["normals"] = self._reference_normals[posture]
            self._reference_props[k].update(reference if show else None, self._template, offset)
            self._reference_actors[k].SetVisibility(show)
            self._reference_labels[k].SetText(3, f"true {posture.replace('_', ' ')}" if show else "")

    # -- colouring -------------------------------------------------------------------------------------------------

    def set_texture(self, uv: np.ndarray | None, image: np.ndarray | None) -> None:
        """The input's texture (uv (N, 2), image (h, w, 3|4) uint8, rows from the top), or None for none."""
        if uv is None or image is None:
            self._texture, self._uv = None, None
        else:
            self._texture = smooth_texture(image)
            self._uv = np.asarray(uv, dtype=np.float32)
        if self.colouring == "texture":
            self.set_colouring("texture" if self._texture is not None else "plain")

    def set_vertex_colours(self, colours: np.ndarray | None) -> None:
        """Per-vertex colours (N, 3) uint8 shown by the "texture" colouring when there is no texture image (a face
        coloured from a photograph), or None for none."""
        self._colours = None if colours is None else np.ascontiguousarray(np.asarray(colours)[:, :3], dtype=np.uint8)
        if self.colouring == "texture":
            self.set_colouring("texture" if self.has_texture else "plain")

    @property
    def has_texture(self) -> bool:
        return self._texture is not None or self._colours is not None

    def set_colouring(self, colouring: str, scalars: Mapping[str, np.ndarray] | None = None,
                      clim: tuple[float, float] | None = None, title: str = "mm", render: bool = True) -> None:
        """"plain", "texture", or "scalars" with posture -> (N,) values (one colour range for all viewports)."""
        if colouring not in COLOURINGS:
            raise ValueError(f"unknown colouring {colouring!r}")
        if colouring == "texture" and not self.has_texture:
            colouring = "plain"
        self.colouring = colouring
        by_vertex = colouring == "texture" and self._texture is None  # per-vertex colours (set_vertex_colours)
        for k, actor in enumerate(self._actors):
            coarse_actor = self._coarse_actors[k] if self._coarse_actors else None
            mesh = self._meshes[k]
            posture = self.postures[k] if k < len(self.postures) else None
            values = None if scalars is None or posture is None else scalars.get(posture)
            if colouring == "scalars" and values is not None:
                values = np.asarray(values, dtype=np.float32)
                mesh.point_data["scalars"] = values
                mesh.point_data.active_scalars_name = "scalars"
                if coarse_actor is not None:
                    self._coarse_meshes[k].point_data["scalars"] = values[self._lod.indices]
                    self._coarse_meshes[k].point_data.active_scalars_name = "scalars"
            if by_vertex and len(self._colours) == mesh.n_points:
                mesh.point_data["colours"] = self._colours
                mesh.point_data.active_scalars_name = "colours"
                if coarse_actor is not None:
                    self._coarse_meshes[k].point_data["colours"] = self._colours[self._lod.indices]
                    self._coarse_meshes[k].point_data.active_scalars_name = "colours"
            for one in (actor, coarse_actor):
                if one is None:
                    continue
                one.mapper.SetScalarVisibility((colouring == "scalars" and values is not None) or by_vertex)
                if by_vertex:  # the colours as they are, by name (not the lookup table over the active scalars)
                    one.mapper.SetScalarModeToUsePointFieldData()
                    one.mapper.SelectColorArray("colours")
                    one.mapper.SetColorModeToDirectScalars()
                else:
                    one.mapper.SetScalarModeToUsePointData()
                    one.mapper.SetColorModeToMapScalars()
                if colouring == "texture":
                    one.texture = self._texture
                else:
                    one.texture = None
            if colouring == "texture" and not by_vertex:
                mesh.active_texture_coordinates = self._uv
                actor.prop.color = "white"
            else:
                actor.prop.color = FACE_COLOUR
                if coarse_actor is not None:
                    coarse_actor.prop.color = FACE_COLOUR
        if colouring == "scalars" and scalars:
            if clim is None:
                high = max(float(np.max(v)) for v in scalars.values()) if scalars else 1.0
                clim = (0.0, max(high, 1e-6))
            self.lookup_table.scalar_range = clim
            for actor in self._actors + self._coarse_actors:
                actor.mapper.scalar_range = clim
            self.colour_bar.set_range(self.lookup_table.values, clim, title)
        self.colour_bar.setVisible(colouring == "scalars" and bool(scalars))
        if render:
            self._render()

    @property
    def colour_range(self) -> tuple[float, float]:
        return tuple(self.lookup_table.scalar_range)

    # -- camera, level of detail -----------------------------------------------------------------------------------

    def reset_camera(self) -> None:
        if not self._meshes:
            return
        self.plotter.subplot(0, 0)
        self.plotter.view_xy()
        self.plotter.reset_camera()
        self.plotter.camera.zoom(1.1 if not self._show_references else 1.35)  # (the pair fills its viewport)
        self._camera_set = True

    def _interacting_with_lod(self) -> bool:
        return self._interacting and bool(self._coarse_actors)

    def set_interacting(self, interacting: bool) -> None:
        """Show the coarse faces (True) or the full ones (False); what the mouse interaction does."""
        self._interacting = bool(interacting)
        if self._fxaa and self._plotter is not None:  # anti-aliasing only on still frames: during a drag the
            for renderer in self._plotter.renderers:  # frame rate matters more
                renderer.SetUseFXAA(not self._interacting)
        if not self._coarse_actors:
            return
        for k in range(9):
            visible = k < len(self.postures)
            self._actors[k].SetVisibility(visible and not self._interacting)
            self._coarse_actors[k].SetVisibility(visible and self._interacting)

    def _on_interaction_started(self, *_):
        self.set_interacting(True)

    def _on_interaction_ended(self, *_):
        self.set_interacting(False)
        self.plotter.render()

    # -- output ----------------------------------------------------------------------------------------------------

    def screenshot(self, path=None, scale: int | None = None) -> np.ndarray:
        """(h, w, 3) uint8 image of the whole grid (also written to `path` when given)."""
        self.set_interacting(False)
        self.plotter.render()
        return self.plotter.screenshot(path, return_img=True, scale=scale)

    def closeEvent(self, event) -> None:  # noqa: N802 (Qt)
        self.close_plotter()
        super().closeEvent(event)


def posture_labels(postures: Sequence[str], prefix: str = "") -> dict[str, str]:
    return {p: f"{prefix}{p.replace('_', ' ')}" for p in postures}
