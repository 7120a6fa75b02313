"""The Database panel's figure (a part of gui.panels.database.DatabasePanel, kept in its own module): the paper's
figure 1 in the scatter -- every shape in PC space coloured by posture or metadata, arrows from the selected
subjects' neutral to their other postures, the input subject and its neighbours highlighted."""

from __future__ import annotations

import numpy as np

from core.database import POSTURES
from gui.views.pc_scatter import category_colours


def posture_caption(posture: str) -> str:
    """A posture as every caption in the app writes it ("wide open"; the Estimate grid's captions too)."""
    return posture.replace("_", " ")


def _age_band(age) -> str:
    try:
        decade = int(float(age)) // 10 * 10
    except (TypeError, ValueError):
        return "unknown"
    return f"{decade}–{decade + 9}"


class DatabaseFigure:
    """Mixed into DatabasePanel: needs its ``document``, ``scatter``, ``_point_rows`` and the combo boxes."""

    def _redraw_scatter(self, *_args, autorange: bool = True) -> None:
        doc = self.document
        database, coefficients = doc.database, doc.model_coefficients
        if database is None or coefficients is None or doc.model is None or len(self._point_rows) == 0:
            return
        x_pc, y_pc = max(self.x_combo.currentIndex(), 0), max(self.y_combo.currentIndex(), 0)
        rows = self._point_rows
        positions = coefficients[rows][:, [x_pc, y_pc]]
        colour_key = self.colour_combo.currentData() or "posture"
        categories, order = self._categories(rows, colour_key)
        names = [f"{database.subjects[r]} · {posture_caption(database.postures[r])}" for r in rows]
        ratio = doc.model.variance_ratio
        self.scatter.set_points(
            positions, names, categories, order,
            title=f"{len(rows)} shapes in PC space ({doc.model_params.selection})",
            # PC scores are mm: the components are orthonormal over the vertices' coordinates in mm (core.pca)
            axis_labels=tuple(f"PC {pc + 1} (mm), {ratio[pc] * 100:.1f}% of the variance" for pc in (x_pc, y_pc)),
            category_labels={p: posture_caption(p) for p in POSTURES} if colour_key == "posture" else None)
        if autorange:
            self.scatter.auto_range()
        self._on_selection_changed()
        self._update_highlights()

    def _categories(self, rows: np.ndarray, key: str) -> tuple[list[str], list[str]]:
        database = self.document.database
        if key == "posture":
            values = [database.postures[r] for r in rows]
            return values, [p for p in POSTURES if p in set(values)]
        values = []
        for r in rows:
            value = database.metadata[database.subjects[r]].get(key)
            values.append(_age_band(value) if key == "age" else ("unknown" if value in (None, "") else str(value)))
        order = sorted(set(values), key=lambda v: (v == "unknown", v))
        return values, order

    def _update_arrows(self) -> None:
        doc = self.document
        database, coefficients = doc.database, doc.model_coefficients
        starts, ends, colours = [], [], []
        if self.arrows_check.isChecked() and database is not None and coefficients is not None:
            x_pc, y_pc = max(self.x_combo.currentIndex(), 0), max(self.y_combo.currentIndex(), 0)
            palette = category_colours([p for p in POSTURES if p in database.posture_names])
            for subject in doc.selected_subjects[:40]:
                if not database.has(subject, "neutral"):
                    continue
                start = coefficients[database.index(subject, "neutral")][[x_pc, y_pc]]
                for posture in database.postures_of(subject):
                    if posture == "neutral":
                        continue
                    starts.append(start)
                    ends.append(coefficients[database.index(subject, posture)][[x_pc, y_pc]])
                    colours.append(palette[posture])
        self.scatter.set_arrows(np.array(starts).reshape(-1, 2), np.array(ends).reshape(-1, 2), colours)

    def _update_highlights(self, *_args) -> None:
        doc = self.document
        database, coefficients = doc.database, doc.model_coefficients
        if database is None or coefficients is None:
            self.scatter.set_highlights(None)
            return
        x_pc, y_pc = max(self.x_combo.currentIndex(), 0), max(self.y_combo.currentIndex(), 0)
        input_position = None
        if doc.input_subject is not None and database.has(doc.input_subject, "neutral"):
            input_position = coefficients[database.index(doc.input_subject, "neutral")][[x_pc, y_pc]]
        positions, weights, labels = [], [], []
        unit = "sd" if doc.estimate is not None and doc.estimate.metric == "mahalanobis" else "mm"
        if doc.estimate is not None:
            for neighbour in doc.estimate.neighbours:
                if database.has(neighbour.subject, "neutral"):
                    positions.append(coefficients[database.index(neighbour.subject, "neutral")][[x_pc, y_pc]])
                    weights.append(neighbour.weight)
                    labels.append(f"{neighbour.subject}  {neighbour.weight:.2f}  ({neighbour.distance:.0f} {unit})")
        self.scatter.set_highlights(input_position, np.array(positions).reshape(-1, 2) if positions else None,
                                    np.array(weights) if weights else None, labels)
