"""ScanView: the one 3D view of a scan for the Scan, Annotate and Fit panels (UI thread only).

It draws a scan's shared display mesh (gui.views.scan_display.display_of: made once per mesh in a worker) with its
texture (smooth, gui.views.mesh_view.smooth_texture), its vertex colours, or in skin colour, shaded with the
worker's normals; and it frames the scan's face (core.facing.face_view, also made in the worker) from the front,
with Front / Side / Reset buttons (MeshView.look). A face in any pose fills most of the view, whatever the scan has
besides (neck, shoulders, hair cap, islands).

    add_scan_actor(plotter, poly, display)    the scan's actor, textured / coloured / plain (also for other plotters)
    ScanView.draw_scan(display)               (re)draw the scan; returns (PolyData, actor)
    ScanView.draw_points(vertices)            a point cloud (no surface yet)
    ScanView.frame_face(face, direction)      look at the face (None: everything drawn, along +z)
"""

from __future__ import annotations

import numpy as np

from gui.views.mesh_view import FACE_COLOUR, MeshView, smooth_texture
from gui.views.scan_display import DisplayMesh, scan_polydata

SPECULAR = 0.2
MARGIN = 1.15  # the view spans this many times the face (its edges, a raw scan's spikes and the turn of Reset)


def add_scan_actor(plotter, poly, display: DisplayMesh | None, name: str = "scan", **options):
    """(Re)add the scan `poly` (scan_polydata(display)) under `name`: with the display's texture when it has one
    (`poly` carries its texture coordinates), else its vertex colours, else in skin colour; smooth with the
    worker's normals (no VTK normals filter). Does not render. Returns the actor."""
    options = dict(name=name, reset_camera=False, smooth_shading=False, specular=SPECULAR, render=False) | options
    if display is not None and display.texture is not None:
        actor = plotter.add_mesh(poly, texture=smooth_texture(display.texture), color="white", scalars=None,
                                 **options)
    elif display is not None and display.colors is not None:
        actor = plotter.add_mesh(poly, scalars=np.asarray(display.colors)[:, :3], rgb=True, **options)
    else:
        actor = plotter.add_mesh(poly, color=FACE_COLOUR, scalars=None, **options)
    actor.prop.interpolation = "phong"
    return actor


class ScanView(MeshView):
    """A MeshView with Front / Side / Reset buttons that draws one scan and frames its face."""

    def __init__(self, parent=None, caption: str = "") -> None:
        super().__init__(parent, caption=caption, camera_buttons=True)
        self.face = None  # the framed core.facing.FaceView, or None

    def draw_scan(self, display: DisplayMesh, name: str = "scan", **options):
        """(Re)draw `display` under `name` (see add_scan_actor; `options` go to add_mesh, e.g. pickable). Does not
        render. Returns (PolyData, actor)."""
        poly = scan_polydata(display)
        return poly, add_scan_actor(self.plotter, poly, display, name=name, **options)

    def draw_points(self, vertices: np.ndarray, name: str = "scan"):
        """(Re)draw a point cloud (a scan without faces) under `name`. Does not render."""
        self.plotter.remove_actor(name, render=False)
        return self.plotter.add_points(np.asarray(vertices, dtype=np.float64), color=FACE_COLOUR, point_size=2.0,
                                       name=name, reset_camera=False, render_points_as_spheres=False, render=False)

    def frame_face(self, face, direction: str = "reset", render: bool = True) -> None:
        """Look at `face` (core.facing.FaceView; Front / Side / Reset look at it from now on) from `direction`
        ("front", "side" or "reset": from the front, a little from the side). None: everything drawn, along +z."""
        self.face = face
        if face is None:
            self.clear_front()
        else:
            self.set_front(face.centre, face.toward, face.up, MARGIN * face.size)
        self.look(direction, render=render)
