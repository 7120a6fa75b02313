"""Render synthetic faces offscreen: contact sheets of neutrals and postures, and the labelled template picture.

    xvfb-run -a python benchmarks/render_contact_sheet.py --out /work/shots/h1 [--features resources/docs/template_features.png]

Writes ``neutrals.png`` (12 subjects of mixed sex and group, front and three-quarter views), ``postures.png``
(3 subjects x the nine postures) and, with --features, the template's feature lines and landmarks. Eyeballs and a
dark mouth cavity are drawn behind the holes as props so the pictures read like faces; they are not part of the mesh.
Also prints how long generating the pictures' faces took.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import pyvista as pv  # noqa: E402

from core.face_props import face_props  # noqa: E402
from core.synth import face, generate  # noqa: E402
from core.synth.generic_mesh import default_generic_mesh  # noqa: E402
from core.synth.postures import POSTURES  # noqa: E402

SKIN = {"asian": (0.93, 0.78, 0.66), "white": (0.96, 0.80, 0.72), "black": (0.55, 0.38, 0.28)}
FRONT = ((0, -25, 520), (0, -25, 60), (0, 1, 0))
THREE_QUARTER = ((330, -10, 420), (0, -25, 60), (0, 1, 0))


def _polydata(vertices: np.ndarray, faces: np.ndarray) -> pv.PolyData:
    return pv.PolyData(np.asarray(vertices, float), np.column_stack([np.full(len(faces), 3), faces]).ravel())


def _add_face(plotter: pv.Plotter, vertices: np.ndarray, colour, generic) -> None:
    template = generic.template
    plotter.add_mesh(_polydata(vertices, template.faces), color=colour, smooth_shading=True, specular=0.15,
                     specular_power=12, ambient=0.12, diffuse=0.85)
    for prop in face_props(vertices, template):  # eyeballs and the mouth interior (core.face_props)
        ball = pv.Sphere(radius=1.0, theta_resolution=32, phi_resolution=32)
        ball.points = prop.points(np.asarray(ball.points) / np.linalg.norm(ball.points, axis=1, keepdims=True))
        plotter.add_mesh(ball, color=prop.colour, smooth_shading=True,
                         specular=0.5 if prop.name.startswith("eye") else 0.0)


def _light(plotter: pv.Plotter) -> None:
    plotter.remove_all_lights()
    plotter.add_light(pv.Light(position=(150, 250, 500), focal_point=(0, -20, 60), intensity=0.9))
    plotter.add_light(pv.Light(position=(-300, 50, 300), focal_point=(0, -20, 60), intensity=0.35))
    plotter.add_light(pv.Light(light_type="headlight", intensity=0.25))


def neutral_sheet(path: Path, seed: int = 0) -> None:
    generic = default_generic_mesh()
    cells = [("male", "asian"), ("female", "asian"), ("male", "white"), ("female", "white"), ("male", "black"),
             ("female", "black")] * 2
    plotter = pv.Plotter(off_screen=True, shape=(4, 6), window_size=(1800, 1500), border=False)
    plotter.set_background("white")
    for k, (sex, group) in enumerate(cells):
        identity = face.sample_identity(np.random.default_rng([seed, 100 + k]), sex, group)
        vertices = generate.generate_face(identity, "neutral", generic=generic)
        for view, camera in enumerate((FRONT, THREE_QUARTER)):
            row, column = 2 * (k // 6) + view, k % 6
            plotter.subplot(row, column)
            _add_face(plotter, vertices, SKIN[group], generic)
            _light(plotter)
            if view == 0:
                plotter.add_text(f"{sex} {group}", font_size=9, color="black")
            plotter.camera_position = camera
    plotter.screenshot(str(path))
    plotter.close()


def posture_sheet(path: Path, seed: int = 0) -> None:
    generic = default_generic_mesh()
    database = generate.generate_database(3, seed=seed, style_correlation=0.7)
    plotter = pv.Plotter(off_screen=True, shape=(6, 9), window_size=(2250, 1620), border=False)
    plotter.set_background("white")
    for s, subject in enumerate(database.subject_ids):
        group = database.metadata[subject]["group"]
        for p, posture in enumerate(POSTURES):
            for view, camera in enumerate((FRONT, THREE_QUARTER)):
                plotter.subplot(2 * s + view, p)
                _add_face(plotter, database.shape(subject, posture), SKIN[group], generic)
                _light(plotter)
                if view == 0:
                    plotter.add_text(posture, font_size=8, color="black")
                plotter.camera_position = camera
    plotter.screenshot(str(path))
    plotter.close()


def features_picture(path: Path) -> None:
    """The template with its feature lines (coloured) and landmarks (labelled), for the README: a front view with
    the landmark names and a three-quarter view that shows the jaw line running to the ear, legend beside it."""
    template = default_generic_mesh().template
    plotter = pv.Plotter(off_screen=True, window_size=(1500, 900), shape=(1, 3), col_weights=[1, 1, 0.42],
                         border=False)
    plotter.set_background("white")
    colours = ["#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#9a6324", "#800000",
               "#469990", "#000075"]
    cameras = (((0, -25, 480), (0, -25, 60), (0, 1, 0)), ((380, -15, 400), (10, -25, 50), (0, 1, 0)))
    for column, camera in enumerate(cameras):
        plotter.subplot(0, column)
        plotter.add_mesh(_polydata(template.vertices, template.faces), color=(0.9, 0.85, 0.8), smooth_shading=True,
                         show_edges=True, edge_color=(0.78, 0.74, 0.7), line_width=0.3)
        for colour, (name, line) in zip(colours, template.feature_lines.items()):
            ids = list(line.vertices) + ([line.vertices[0]] if line.closed else [])
            plotter.add_mesh(pv.lines_from_points(template.vertices[ids] + [0, 0, 0.6]), color=colour,
                             line_width=5)
        if column == 0:
            points = np.array([template.vertices[v] for v in template.landmarks.values()]) + [0, 0, 1.0]
            plotter.add_point_labels(points, list(template.landmarks), point_size=9, font_size=11,
                                     point_color="black", text_color="black", shape_opacity=0.6, always_visible=True)
        plotter.camera_position = camera
    plotter.subplot(0, 2)
    for colour, name in zip(colours, template.feature_lines):
        plotter.add_mesh(pv.Line((0, 0, 0), (1, 0, 0)), color=colour, line_width=5, label=name, opacity=0.0)
    plotter.add_legend(bcolor="white", size=(0.95, 0.6), face="line", loc="center left")
    plotter.screenshot(str(path))
    plotter.close()
    _shrink_png(path)


def _shrink_png(path: Path) -> None:
    from PIL import Image

    image = Image.open(path).convert("RGB").quantize(colors=256, method=Image.Quantize.FASTOCTREE)
    image.save(path, optimize=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--features", type=Path)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    neutral_sheet(args.out / "neutrals.png", args.seed)
    posture_sheet(args.out / "postures.png", args.seed)
    if args.features:
        args.features.parent.mkdir(parents=True, exist_ok=True)
        features_picture(args.features)
    print(f"rendered in {time.perf_counter() - started:.1f} s")


if __name__ == "__main__":
    main()
