"""MeshView: a QWidget holding one pyvistaqt QtInteractor (composed, not subclassed) showing one face.

The view keeps one PolyData per shown mesh and updates its points in place when only the vertices change (the
same topology), which is much faster than re-adding an actor. ``close()`` closes the plotter; call it at teardown
(the main window does, through the panels' ``close_views``).

The plotter is created on first use (``plotter``, ``show_mesh``, ``snapshot``), not in the constructor: importing
pyvistaqt (pyvista.plotting, matplotlib, the VTK rendering modules) costs seconds, and an empty view looks the same
without it (a plain widget with the plotter's background colour), so the main window can be on screen before.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import numpy as np
from PySide6.QtCore import QSize, Qt
from PySide6.QtGui import QColor, QImage
from PySide6.QtOpenGLWidgets import QOpenGLWidget
from PySide6.QtWidgets import QHBoxLayout, QLabel, QSizePolicy, QToolButton, QVBoxLayout, QWidget

if TYPE_CHECKING:
    import pyvista as pv
    from pyvistaqt import QtInteractor

FACE_COLOUR = "#d9b99b"
BACKGROUND = "#2b2b2b"
GL_COLOR_BUFFER_BIT = 0x4000
SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast")  # Mesa's software rasterisers (renderer strings)


def _faces_for_vtk(faces: np.ndarray) -> np.ndarray:
    faces = np.asarray(faces, dtype=np.int64)
    return np.column_stack([np.full(len(faces), 3, dtype=np.int64), faces]).ravel()


@functools.cache
def _uses_egl() -> bool:
    from pyvista.plotting.utilities.gl_checks import uses_egl

    return uses_egl()


@functools.cache
def software_gl() -> bool:
    """Whether VTK's OpenGL is a software rasteriser (Mesa's llvmpipe or softpipe, swrast): the renderer string of
    a small off-screen render window (made once per process, see :func:`check_gl_backend`)."""
    import vtk

    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetSize(8, 8)
    window.AddRenderer(vtk.vtkRenderer())
    try:
        window.Render()
        capabilities = window.ReportCapabilities() or ""
    finally:
        window.Finalize()
    renderer = next((line.split(":", 1)[1] for line in capabilities.splitlines()
                     if line.lower().startswith("opengl renderer string")), "")
    return any(name in renderer.lower() for name in SOFTWARE_RENDERERS)


def check_gl_backend() -> bool:
    """Whether VTK renders through EGL / OSMesa (pyvista's check), and whether its OpenGL is software
    (:func:`software_gl`), each made once per process. Call it off the UI thread or before the window is shown:
    each check makes and destroys a VTK render window, which on the UI thread of a window on screen left Qt's
    compositor without its OpenGL context (the first plotter made after the window was shown crashed it:
    "QBackingStoreDefaultCompositor: Failed to build graphics pipeline", then a segfault)."""
    software_gl()
    return _uses_egl()


def smooth_texture(image: np.ndarray) -> "pv.Texture":
    """A VTK texture of `image` ((h, w, 3|4) uint8, rows from the top) drawn smoothly: linear interpolation and
    mipmaps (VTK's default, nearest texel, shows a photograph's or a scan's texture as blocks up close)."""
    import pyvista as pv

    texture = pv.Texture(np.ascontiguousarray(np.flipud(np.asarray(image))))
    texture.interpolate = True
    texture.mipmap = True
    return texture


def enable_fxaa(plotter, all_renderers: bool = False) -> bool:
    """FXAA on the plotter's renderer (or all of them), as ``plotter.enable_anti_aliasing("fxaa")`` does, but with
    pyvista's check for an EGL / OSMesa build of VTK (SSAA there) made once per process: it makes and destroys a
    render window each time (~0.1 s per renderer; ~0.9 s for the 3x3 expression grid, at start-up).

    None on software OpenGL (:func:`software_gl`): there FXAA's pass costs more than the frame it smooths
    (measured under Xvfb with llvmpipe, one face at 500 x 800 pixels: a frame 40 -> 104 ms, and its first frame,
    the FXAA shader's compilation, 176 -> 368 ms of the UI thread), so a view turned with the mouse would run at
    half the rate; the edges are left as they are drawn.

    Returns whether the renderers use FXAA now (not on software OpenGL, nor SSAA's EGL / OSMesa builds)."""
    plotter.render_window.SetMultiSamples(0)
    if software_gl():
        return False
    for renderer in (plotter.renderers if all_renderers else [plotter.renderer]):
        if _uses_egl():
            renderer.enable_anti_aliasing("ssaa")
        else:
            renderer.SetUseFXAA(True)
            renderer.Modified()
    return not _uses_egl()


FRONT_MARGIN = 0.55  # the face's extent over the view's, halved: 10% to spare from the front and the side
RESET_MARGIN = 0.62  # ... and from the first view, 20 degrees to the side


class _Placeholder(QOpenGLWidget):
    """An OpenGL surface cleared to the plotter's background. It is a QOpenGLWidget as the QtInteractor is, so a
    window that shows one composites through OpenGL from its first paint: the first QOpenGLWidget shown in a window
    painted without one switches the whole window to OpenGL composition (~140 ms on the UI thread under software
    OpenGL, on top of the plotter's own first frame)."""

    def __init__(self, background: str) -> None:
        super().__init__()
        self._background = QColor(background)

    def sizeHint(self) -> QSize:  # noqa: N802 - Qt API
        return QSize(400, 400)  # as pyvistaqt's QtInteractor (without it a splitter gave the Estimate grid no width
        # beside the photograph)

    def paintGL(self) -> None:  # noqa: N802 - Qt API
        gl = self.context().functions()
        gl.glClearColor(self._background.redF(), self._background.greenF(), self._background.blueF(), 1.0)
        gl.glClear(GL_COLOR_BUFFER_BIT)


def placeholder(background: str = BACKGROUND) -> QWidget:
    """A widget of the plotter's background colour that stands in for a QtInteractor not made yet: its size hint
    and size policy are the QtInteractor's, so layouts and splitters give it the same room."""
    widget = _Placeholder(background)
    widget.setObjectName("mesh_view_placeholder")
    widget.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
    return widget


def swap_in(owner: QWidget, stand_in: QWidget, widget: QWidget) -> None:
    """Put `widget` (a QtInteractor made on first use) where `stand_in` is in `owner`'s layout, and drop the stand-in.
    Made after `owner` was shown (Qt shows such a child only when asked), it is shown and given its size now, not at
    the next layout pass, so a first frame fits."""
    owner.layout().replaceWidget(stand_in, widget)
    if owner.isVisible():
        widget.show()
        owner.layout().activate()
    stand_in.hide()
    stand_in.deleteLater()


class LazyPlotter:
    """A view (a QWidget mixin) whose QtInteractor is made on first use, by :meth:`_make_plotter`: start-up builds
    hidden panels, and an empty view looks the same without one. Until then :func:`placeholder` stands in for it in
    the view's layout (:meth:`_add_placeholder`). ``close_plotter`` closes it for good."""

    _plotter = None
    _made = None  # a QtInteractor made by make_plotter, not yet in the layout
    _placeholder = None
    _closed = False

    def _add_placeholder(self, layout, background: str = BACKGROUND, stretch: int = 0) -> None:
        self._placeholder = placeholder(background)
        layout.addWidget(self._placeholder, stretch)

    def _make_plotter(self):
        raise NotImplementedError

    def make_plotter(self) -> None:
        """Make the QtInteractor now, hidden; the first use of :attr:`plotter` shows it. Start-up makes it and
        shows it (its first OpenGL frame) in two event-loop turns: each costs ~0.1-0.2 s of the UI thread under
        software OpenGL."""
        if self._plotter is None and self._made is None and not self._closed:
            self._made = self._make_plotter()

    @property
    def plotter(self):
        """The pyvistaqt QtInteractor, made on first use."""
        if self._plotter is None:
            if self._closed:
                raise RuntimeError(f"{type(self).__name__} is closed")
            plotter, self._made = self._made or self._make_plotter(), None
            self._plotter = plotter
            swap_in(self, self._placeholder, plotter)
            self._placeholder = None
        return self._plotter

    @property
    def has_plotter(self) -> bool:
        return self._plotter is not None

    @property
    def closed(self) -> bool:
        return self._closed

    def close_plotter(self) -> None:
        if not self._closed:
            self._closed = True
            for plotter in (self._plotter, self._made):
                if plotter is not None:
                    plotter.close()
            self._made = None


class MeshView(LazyPlotter, QWidget):
    """One 3D view of a face mesh, with an optional caption above it."""

    def __init__(self, parent: QWidget | None = None, caption: str = "", camera_buttons: bool = False,
                 shape: tuple[int, int] = (1, 1)) -> None:
        """shape : viewports (rows, columns) of the one render window, their cameras linked (``look`` moves all)."""
        super().__init__(parent)
        self._shape = tuple(shape)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.setSpacing(2)
        self.caption = QLabel(caption)
        self.caption.setAlignment(Qt.AlignmentFlag.AlignCenter)
        self.caption.setObjectName("mesh_view_caption")
        self.camera_buttons: dict[str, QToolButton] = {}
        if camera_buttons:  # Front / Side / Reset beside the caption (see look)
            row = QHBoxLayout()
            row.addWidget(self.caption, 1)
            for name, tip in (("front", "Look at the face from the front"),
                              ("side", "Look at the face from its left side"),
                              ("reset", "The first view: from the front, a little from the side")):
                button = QToolButton(text=name.capitalize(), objectName=f"view_{name}", toolTip=tip)
                button.clicked.connect(lambda _checked=False, n=name: self.look(n))
                row.addWidget(button)
                self.camera_buttons[name] = button
            layout.addLayout(row)
        else:
            layout.addWidget(self.caption)
        self._front: tuple | None = None  # (centre, toward, up, size): see set_front
        self._looked: tuple | None = None  # (direction, camera state) of the last look, see resizeEvent
        self._add_placeholder(layout, stretch=1)  # stands in for the plotter until it is made
        self._mesh: pv.PolyData | None = None
        self._faces_key: tuple[int, int] | None = None
        self._props = None  # gui.views.face_props.FaceProps, made for the first face shown with its template

    def _make_plotter(self) -> QtInteractor:
        from pyvistaqt import QtInteractor

        # No multisampling (as the expression grid): on software OpenGL 4x MSAA costs ~3x the frame time (~350
        # instead of ~140 ms for a 250k-face display copy, what a scan panel draws); FXAA smooths edges for less.
        plotter = QtInteractor(self, auto_update=False, multi_samples=0, shape=self._shape, border=False)
        plotter.ren_win.SetMultiSamples(0)
        enable_fxaa(plotter, all_renderers=self._shape != (1, 1))
        plotter.set_background(BACKGROUND)
        if self._shape != (1, 1):
            plotter.link_views()
        return plotter

    def set_front(self, centre, toward, up, size=None) -> None:
        """Where the face is: its centre (3,), the direction it faces (toward the viewer, (3,)), its up (3,) and
        its size in mm: one number (its larger extent), or (width, height) across and along up; None: frame
        everything drawn. Front / Side / Reset look at it from there."""
        toward = np.asarray(toward, dtype=float)
        toward = toward / np.linalg.norm(toward)
        up = np.asarray(up, dtype=float)
        up = up - (up @ toward) * toward
        up = up / np.linalg.norm(up)
        self._front = (np.asarray(centre, dtype=float), toward, up, size)

    def clear_front(self) -> None:
        """Forget the face (set_front): Front / Side / Reset frame everything drawn, seen along +z."""
        self._front = None

    def look(self, direction: str = "reset", render: bool = True) -> None:
        """Point the camera at the face (set_front; else everything drawn, seen along +z with +y up) from the
        "front", its left "side", or "reset": the first view, from the front a little from the side. Plain VTK
        camera calls, one render at the end."""
        if self._closed:
            return
        renderer = self.plotter.renderer
        if self._front is None:
            bounds = np.asarray(renderer.ComputeVisiblePropBounds(), dtype=float).reshape(3, 2)
            centre, toward, up, size = bounds.mean(axis=1), np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]), None
        else:
            centre, toward, up, size = self._front
        if direction == "side":
            toward = np.cross(up, toward)
        camera = renderer.GetActiveCamera()
        distance = 500.0
        if size is not None:  # the face's height and width both inside the viewport (the view angle is vertical)
            face_width, face_height = (size, size) if np.isscalar(size) else size
            left, bottom, right, top = renderer.GetViewport()  # (the widget's size: the render window's may lag)
            width, height = self.width() * (right - left), self.height() * (top - bottom)
            extent = max(face_height, face_width * height / width) if width > 0 and height > 0 \
                else max(face_width, face_height)
            # (the first view turns 20 degrees to the side: the face's depth then widens it on screen)
            margin = RESET_MARGIN if direction == "reset" else FRONT_MARGIN
            distance = margin * extent / np.tan(np.radians(camera.GetViewAngle()) / 2)
        camera.SetFocalPoint(*centre)
        camera.SetPosition(*(centre + distance * toward))
        camera.SetViewUp(*up)
        if direction == "reset":
            camera.Azimuth(-20.0)
            camera.Elevation(8.0)
            camera.OrthogonalizeViewUp()
        if size is None:
            renderer.ResetCamera()
        renderer.ResetCameraClippingRange()
        self._looked = (direction, self._camera_state())
        if render:
            self.plotter.render()

    def _camera_state(self) -> tuple:
        camera = self.plotter.renderer.GetActiveCamera()
        return camera.GetPosition() + camera.GetFocalPoint() + camera.GetViewUp()

    def resizeEvent(self, event) -> None:  # noqa: N802 - Qt API
        """A new shape of the view frames the face again, unless the camera was moved since it was framed (the
        first frame is often made before the window's layout gives the view its size)."""
        super().resizeEvent(event)
        if self._looked is not None and self._plotter is not None and not self._closed \
                and np.allclose(self._camera_state(), self._looked[1]):
            self.look(self._looked[0])

    def set_caption(self, text: str) -> None:
        self.caption.setText(text)

    def show_mesh(self, vertices: np.ndarray, faces: np.ndarray, caption: str | None = None,
                  reset_camera: bool | None = None, template=None) -> None:
        """Show a mesh; with the same topology as the last one only the points are replaced.

        template : the mesh's core.template.Template when it is a face in that topology: eyeballs and a mouth
            interior are drawn behind its openings (gui.views.face_props); None draws none.
        """
        if self._closed:
            return
        import pyvista as pv

        vertices = np.asarray(vertices, dtype=np.float64)
        key = (id(faces), len(faces))
        if self._mesh is not None and self._faces_key == key and self._mesh.n_points == len(vertices):
            self._mesh.points = vertices
            first = False
        else:
            self.plotter.remove_actor("face", render=False)  # (Plotter.clear would also remove the lights)
            self._mesh = pv.PolyData(vertices.copy(), _faces_for_vtk(faces))
            self._faces_key = key
            self.plotter.add_mesh(self._mesh, color=FACE_COLOUR, smooth_shading=True, specular=0.2,
                                  name="face", reset_camera=False, render=False)  # (one render, at the end)
            first = True
        if self._props is None and template is not None:
            from gui.views.face_props import FaceProps

            self._props = FaceProps(self.plotter.renderer)
        if self._props is not None:
            self._props.update(vertices, template if template is not None
                               and template.n_vertices == len(vertices) else None)
        if caption is not None:
            self.set_caption(caption)
        if reset_camera or (reset_camera is None and first):  # the whole face, from the front a little from the side
            low, high = vertices.min(axis=0), vertices.max(axis=0)
            self.set_front((low + high) / 2, (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), tuple(1.1 * (high - low)[:2]))
            self.look("reset", render=False)
        self.plotter.render()

    def clear(self, caption: str = "") -> None:
        if self._closed:
            return
        self._mesh = None
        self._faces_key = None
        self.set_caption(caption)
        if self._props is not None:
            self._props.update(None, None)
        if self._plotter is not None:
            self._plotter.remove_actor("face", render=False)
            self._plotter.render()

    @property
    def points(self) -> np.ndarray | None:
        return None if self._mesh is None else np.asarray(self._mesh.points)

    def snapshot(self) -> QImage:
        """The rendered 3D image (QWidget.grab cannot read an OpenGL surface reliably)."""
        self.plotter.render()
        image = np.ascontiguousarray(self.plotter.screenshot(return_img=True))
        height, width = image.shape[:2]
        qimage = QImage(image.data, width, height, 3 * width, QImage.Format.Format_RGB888)
        return qimage.copy()

    def close(self) -> bool:
        self.close_plotter()
        return super().close()
