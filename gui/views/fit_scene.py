"""Drawing a fit and its scan (shared by the Fit panel and the batch Review panel; UI thread only).

    draw_scan(plotter, poly, residual, limit)   the scan, plain or as the residual heat map with its colour bar
    draw_fit(plotter, poly, opacity)            the fit over it, drawn in front of a coincident scan
    draw_fit_outline(plotter, poly)             the fit's border and holes: what stands for it over the heat map
    draw_folds(plotter, vertices, faces)        the fit's flipped triangles in red
    remove_scalar_bar(plotter)                  the heat map's colour bar, if any
    show_qa(label, qa)                          the QA verdict and reasons (core.fit_quality.verdict) as a banner
    face_front(template, vertices, to_scan)     where the fitted face is and which way it faces (MeshView.set_front)
"""

from __future__ import annotations

import html

import numpy as np

from gui.views.mesh_view import _faces_for_vtk
from gui.views.scan_view import add_scan_actor

FIT_COLOUR = "#6fa8ff"
FOLD_COLOUR = "#ff3030"
NO_DATA_COLOUR = "#6a6a6a"
QA_COLOURS = {"pass": "#7fd67f", "check": "#ffc857", "fail": "#ff7070"}
HEAT_MAP = "inferno"


def residual_bar(title: str = "scan to fit (mm)", position_x: float = 0.86) -> dict:
    """The heat map's colour bar: vertical, at the right of its viewport."""
    return {"title": title, "vertical": True, "position_x": position_x, "position_y": 0.15, "height": 0.7, "width": 0.06,
            "n_labels": 5, "fmt": "%.2f", "color": "white"}


def remove_scalar_bar(plotter) -> None:
    try:
        plotter.remove_scalar_bar()
    except (KeyError, IndexError, AttributeError, StopIteration):
        pass


def draw_scan(plotter, poly, residual_mm: np.ndarray | None = None, limit_mm: float = 1.0, name: str = "scan",
              bar: dict | None = None, display=None):
    """(Re)add the scan `poly` (gui.views.scan_display.scan_polydata of `display`) under `name`: as the scan views
    draw it (its texture or colours when `display` has them: gui.views.scan_view.add_scan_actor), or coloured by
    `residual_mm` (one value per point of `poly`, NaN grey) from 0 to `limit_mm` with a colour bar (`bar`: its
    arguments, default :func:`residual_bar`). Returns the actor; does not render."""
    plotter.remove_actor(name, render=False)
    if residual_mm is not None:
        poly.point_data["residual_mm"] = np.asarray(residual_mm, dtype=np.float64)
        actor = plotter.add_mesh(poly, scalars="residual_mm", cmap=HEAT_MAP, clim=(0.0, limit_mm),
                                 nan_color=NO_DATA_COLOUR, name=name, reset_camera=False, render=False,
                                 scalar_bar_args=bar or residual_bar())
        actor.prop.interpolation = "phong"  # smooth, with the display mesh's normals (no VTK normals filter)
        return actor
    return add_scan_actor(plotter, poly, display, name=name)


def fit_polydata(vertices: np.ndarray, faces: np.ndarray):
    import pyvista as pv

    return pv.PolyData(np.array(vertices, dtype=np.float64), _faces_for_vtk(np.asarray(faces)))


def draw_fit(plotter, poly, opacity: float = 0.6, name: str = "fit"):
    """(Re)add the fit `poly` in blue at `opacity`, pulled toward the camera where it coincides with the scan (a fit
    lies on its scan: without the offset the two surfaces fight for the same pixels and speckle)."""
    actor = plotter.add_mesh(poly, color=FIT_COLOUR, smooth_shading=True, specular=0.3, name=name,
                             reset_camera=False, opacity=opacity, render=False)
    mapper = actor.GetMapper()
    mapper.SetResolveCoincidentTopologyToPolygonOffset()
    mapper.SetRelativeCoincidentTopologyPolygonOffsetParameters(-1.0, -4.0)
    return actor


def draw_fit_outline(plotter, poly, name: str = "fit_outline"):
    """(Re)add the fit's outline: the edges of its border and of its eye and mouth holes. Over the residual heat
    map it stands for the fit, which shows where the fit is without hiding the map (the fit's surface in front of it,
    even at 60%, tinted every colour of the map blue; its wireframe, 13k vertices, screened it)."""
    outline = poly.extract_feature_edges(boundary_edges=True, feature_edges=False, manifold_edges=False,
                                         non_manifold_edges=False)
    return plotter.add_mesh(outline, color=FIT_COLOUR, line_width=2.5, name=name, reset_camera=False, render=False)


def draw_folds(plotter, vertices: np.ndarray, faces: np.ndarray | None, name: str = "folds"):
    """The fit's flipped triangles `faces` (k, 3) in red over the fit with `vertices`; none drawn when empty."""
    plotter.remove_actor(name, render=False)
    if faces is None or not len(faces):
        return None
    import pyvista as pv

    poly = pv.PolyData(np.asarray(vertices, dtype=np.float64), _faces_for_vtk(np.asarray(faces)))
    return plotter.add_mesh(poly, color=FOLD_COLOUR, name=name, reset_camera=False, render=False, show_edges=True,
                            edge_color=FOLD_COLOUR, line_width=2)


def show_qa(label, qa: dict | None) -> None:
    """The report's QA verdict on `label` (a rich-text QLabel): a green / amber / red banner with its reasons and
    the thresholds as its tooltip; hidden without a verdict."""
    if not qa or "verdict" not in qa:
        label.setVisible(False)
        return
    colour = QA_COLOURS.get(qa["verdict"], QA_COLOURS["check"])
    reasons = qa.get("reasons") or ["every measure within its pass threshold (hover for the thresholds)"]
    items = "".join(f"<li>{html.escape(str(reason))}</li>" for reason in reasons)
    counts = ""
    if "flipped_triangles" in qa:
        counts = (f" &nbsp; {qa['flipped_triangles']:,} flipped, {qa.get('degenerate_triangles', 0):,} degenerate "
                  "triangles")
    label.setText(f"<b>QA: {html.escape(str(qa['verdict']).upper())}</b>{counts}"
                  f"<ul style='margin-left: -20px; margin-top: 2px; margin-bottom: 0px'>{items}</ul>")
    label.setStyleSheet(f"QLabel#{label.objectName()} {{ background: {colour}; color: #101010; padding: 6px; "
                        "border-radius: 4px; }")
    label.setToolTip("Thresholds: " + ", ".join(f"{k} {v:g}" for k, v in qa.get("thresholds", {}).items()))
    label.setVisible(True)


def face_front(template, vertices: np.ndarray, template_to_scan: np.ndarray) -> tuple:
    """(centre, toward, up, (width, height)) of the fitted face for MeshView.set_front: the template's +z and +y
    turned into the scan's frame by `template_to_scan` (4, 4), and the extent of its face region across and along
    that up (a box in the scan's axes was the face's 3D diagonal in a turned scan: the face framed at half size);
    `vertices` (N, 3) the fit in the scan's frame. A raw scan's neck, shoulders and hair cap stay at the edges of
    the view."""
    rotation = np.asarray(template_to_scan, dtype=np.float64)[:3, :3]
    front = rotation @ np.array([0.0, 0.0, 1.0])
    up = rotation @ np.array([0.0, 1.0, 0.0])
    front, up = front / np.linalg.norm(front), up / np.linalg.norm(up)
    right = np.cross(up, front)
    face = np.asarray(vertices, dtype=np.float64)[template.region("face")]
    across, along, depth = face @ right, face @ up, face @ front
    middle = ((across.min() + across.max()) / 2, (along.min() + along.max()) / 2, (depth.min() + depth.max()) / 2)
    centre = middle[0] * right + middle[1] * up + middle[2] * front
    return centre, front, up, (float(np.ptp(across)), float(np.ptp(along)))
