"""The Estimate panel's inputs besides a database subject (a part of gui.panels.estimate.EstimatePanel, kept in its
own module): approved neutral fits of the workspace, mesh files in the template's topology, and photographs.

A photograph (Open… or dropped on the panel or on the photograph beside the grid) is read, and the neutral shape
model (PCA of the open database's neutral faces) built, in a worker; the face is then detected and fitted by
core.photo.photo_job in the child process of gui.cleanup_process (MediaPipe's OpenCV brings Qt plugins of its own:
never in the GUI process), with progress and Cancel (which kills the child). The fitted neutral, coloured from the
photograph, becomes the input through gui.commands.SetInputMesh with its :class:`PhotoInput` (the Document's
``input_photo``): the estimate, the Animate panel and its GIF / MP4 export follow it as for any input. The
photograph is shown beside the grid with the detected points (gui.views.photo_view).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PySide6.QtWidgets import QFileDialog

from core.errors import OmoteError
from core.jobs import read_mesh_job
from core.progress import Progress
from gui.commands import SetInputMesh
from gui.views.photo_view import IMAGE_SUFFIXES, ImageDropTarget
from gui.workers import report_error, run_job

log = logging.getLogger("omote.gui")

MESH_FILTER = "Meshes (*.ply *.obj *.stl *.off *.vtk *.vtp)"
PHOTO_FILTER = "Photographs (" + " ".join(f"*{suffix}" for suffix in IMAGE_SUFFIXES) + ")"


@dataclass(frozen=True, eq=False)
class PhotoInput:
    """A photograph and the neutral fitted to it: path, image (h, w, 3) uint8 RGB, fit (core.photo.PhotoFit)."""

    path: Path
    image: np.ndarray
    fit: object

    def summary(self) -> str:
        fit = self.fit
        text = (f"{self.path.name}: reprojection error mean {fit.reprojection_px[0]:.1f} px, p95 "
                f"{fit.reprojection_px[1]:.1f} px; focal length {fit.camera.focal_px:.0f} px "
                f"({fit.camera.focal_source}); turned {fit.camera.yaw_deg:.0f} degrees")
        return text + "".join(f"; {warning}" for warning in fit.warnings)


def photo_fit_job(path: Path, database):
    """Worker job: the photograph and its EXIF focal length, the neutral model of `database`, then the fit in the
    child process; returns (PhotoInput, the fitted neutral as a core.mesh.Mesh coloured from the photograph)."""
    from core.mesh import Mesh
    from core.photo import neutral_model, read_photo
    from gui.cleanup_process import child_photo, in_child

    yield Progress(0.0, f"reading {path.name}")
    image, focal = read_photo(path)
    yield Progress(0.05, "building the neutral shape model")
    source = neutral_model(database)
    fit = yield from in_child(child_photo, (image, source, focal), "fitting the face to the photograph", (0.1, 0.98))
    mesh = Mesh(np.asarray(fit.neutral, dtype=np.float64), database.faces, colors=fit.colours,
                metadata={"source": f"photograph {path.name}"})
    return PhotoInput(Path(path), image, fit), mesh


class EstimateInputs(ImageDropTarget):
    """Mixed into EstimatePanel: needs its Document, the input widgets and ``photo_view``."""

    # -- approved neutral fits of the workspace (stored by the Fit panel) -----------------------------------------

    _STACK = {"subject": 0, "file": 1, "fit": 2, "photo": 3}

    def approved_neutral_fits(self) -> list:
        """The workspace's accepted fits whose posture is neutral (core.workspace.Fit records)."""
        workspace = self.document.workspace_or_recovery()
        if workspace is None:
            return []
        try:
            return [f for f in workspace.fits()
                    if f.qa_verdict == "accepted" and f.parameters.get("posture", "neutral") == "neutral"]
        except OmoteError as error:
            log.warning("listing workspace fits: %s", error)
            return []

    def _fit_of(self, path):
        if path is None:
            return None
        return next((f for f in self.approved_neutral_fits() if Path(f.mesh_file) == Path(path)), None)

    def refresh_fits(self) -> None:
        current = self.fit_combo.currentData()
        self.fit_combo.blockSignals(True)
        self.fit_combo.clear()
        self.fit_combo.addItem("(choose an approved fit)", None)
        for record in self.approved_neutral_fits():
            subject = record.parameters.get("subject") or "?"
            self.fit_combo.addItem(f"fit {record.id}: {subject} ({record.parameters.get('scan_name', 'scan')})",
                                   record.id)
        self.fit_combo.setCurrentIndex(max(0, self.fit_combo.findData(current)))
        self.fit_combo.blockSignals(False)

    def choose_fit(self, fit_id: int | None) -> None:
        """Use an approved neutral workspace fit (template topology, template frame) as the input (read in a
        worker)."""
        record = next((f for f in self.approved_neutral_fits() if f.id == fit_id), None)
        if record is None:
            return
        self.kind_combo.setCurrentIndex(self.kind_combo.findData("fit"))
        self.fit_combo.setCurrentIndex(max(0, self.fit_combo.findData(fit_id)))
        self.open_mesh(record.mesh_file)

    def open_mesh_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Open a neutral face in the template's topology", "", MESH_FILTER)
        if path:
            self.open_mesh(path)

    def open_mesh(self, path: str | Path) -> None:
        """Read a mesh file (in a worker) and use it as the input."""
        template = None if self.document.database is None else self.document.database.template

        def done(mesh):
            try:
                if template is not None:
                    template.check_shape(mesh.vertices, Path(path).name)
            except OmoteError as error:
                report_error(self, "opening the input face", error)
                return
            self.document.undo_stack.push(SetInputMesh(self.document, mesh, Path(path)))

        run_job(self, lambda: read_mesh_job(path), done, description=f"reading {Path(path).name}")

    # -- photographs ---------------------------------------------------------------------------------------------

    def open_photo_dialog(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "Open a photograph of a face seen from the front", "",
                                              PHOTO_FILTER)
        if path:
            self.open_photo(path)

    def open_photo(self, path: str | Path) -> None:
        """Fit the open database's neutral model to the face in the photograph `path` (a worker and the child
        process; progress and Cancel) and use it as the input (one undo step)."""
        database = self.document.database
        if database is None:
            report_error(self, "opening a photograph", OmoteError("open a database first: its neutral faces are "
                                                                  "the shape model fitted to the photograph"))
            return
        path = Path(path)
        if self._photo_job is not None and self._photo_job.running:
            self._photo_job.cancel()
        self.kind_combo.setCurrentIndex(self.kind_combo.findData("photo"))
        self.photo_label.setText(f"fitting {path.name}…")

        def done(result) -> None:
            photo, mesh = result
            if database is not self.document.database:
                return
            self.document.undo_stack.push(SetInputMesh(self.document, mesh, path, photo))

        def failed(error) -> None:
            self._show_photo()
            self._show_status(str(error), error=True)
            report_error(self, f"fitting {path.name}", error)
            self.photo_finished.emit()

        def finished() -> None:
            self._photo_job = None

        self._photo_job = run_job(self, lambda: photo_fit_job(path, database), done, failed,
                                  description=f"fitting the face in {path.name}",
                                  on_cancel=lambda: (self._show_photo(), self.photo_finished.emit()))
        self._photo_job.finished.connect(finished)

    def cancel_photo(self) -> None:
        if self._photo_job is not None:
            self._photo_job.cancel()

    def _show_photo(self) -> None:
        """The photograph input (label, and the photograph with its points beside the grid) from the Document."""
        from core.photo import table_points

        photo = self.document.input_photo
        if photo is None:
            self.photo_label.setText("no photograph")
            self.photo_view.set_photo(None)
        else:
            self.photo_label.setText(photo.path.name)
            self.photo_label.setToolTip(photo.summary())
            self.photo_view.set_photo(photo.image, photo.fit.landmarks_px, table_points(),
                                      f"{len(photo.fit.landmarks_px)} points found (yellow: fitted); "
                                      f"{photo.fit.reprojection_px[0]:.1f} px mean error")
        self.photo_view.setVisible(photo is not None or self.kind_combo.currentData() == "photo")

    def take_dropped_image(self, path: str) -> None:  # a photograph dropped on the panel (ImageDropTarget)
        self.open_photo(path)
