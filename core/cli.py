"""The `omote` command line: thin argument parsing over the functions in core/.

Every user error (bad argument, bad file) ends as one line on stderr and exit code 2; never a traceback. A bug
ends as one line too (exit code 1), its traceback in a log file (:func:`internal_error_log`).
Subcommands register themselves in ``COMMANDS`` below: each entry is a function ``add(subparsers)`` that adds its
parser and sets ``handler`` with ``parser.set_defaults(handler=...)``; a handler takes the parsed arguments and
returns an exit code.

The desktop app (no subcommand, ``demo``, ``--screenshot``) is launched by ``gui.launch`` when Qt is available;
this module only describes those options so that ``omote --help`` lists them.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

from core import arguments
from core.errors import OmoteError


class UsageError(OmoteError):
    """A bad command-line argument."""


class _HelpFormatter(argparse.HelpFormatter):
    """Help that states every option's default: ``(default: X)`` is added where the help text does not say it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (not action.option_strings or "default" in text.lower() or default is None or default is False
                or default is argparse.SUPPRESS or (isinstance(default, (list, tuple)) and not default)):
            return text
        shown = ",".join(map(str, default)) if isinstance(default, (list, tuple)) else str(default)
        return f"{text} (default: {shown.replace('%', '%%')})".lstrip()


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # argparse prints usage + message and exits 2; we want one line
        raise UsageError(f"{_command_name(self.prog)}{message}")


def _command_name(prog: str) -> str:
    """``"synth: "`` for the parser of ``omote synth`` (the error line already begins with ``omote: error:``), ``""``
    for ``omote`` itself."""
    name = prog.removeprefix("omote").strip()
    return f"{name}: " if name else ""


def _run_job(job):
    """Run a core job with its progress on stderr (core.progress.TextProgress: a carriage-return line on a
    terminal, plain lines in a pipe or a log; stdout keeps only the command's result)."""
    from core.progress import run_with_text_progress

    return run_with_text_progress(job)


def _after_checks(job, on_start: Callable[[], None]):
    """`job`, calling `on_start` at its first progress report (a job checks its arguments before its first yield)."""
    try:
        first = next(job)
    except StopIteration as stop:
        return stop.value
    on_start()
    yield first
    return (yield from job)


def _print_json(value) -> None:
    from core.jsonfile import dumps

    print(dumps(value, indent=2))


# -- omote db ... ----------------------------------------------------------------------------------------------------


def _add_db(subparsers) -> None:
    db = subparsers.add_parser("db", help="build, inspect, export and model face databases")
    commands = db.add_subparsers(dest="db_command", metavar="COMMAND", parser_class=_Parser)
    db.set_defaults(handler=lambda args: _missing_subcommand(db))

    p = commands.add_parser("import", help="build a database from meshes listed in a CSV manifest")
    p.add_argument("manifest", type=Path, help="CSV with columns subject,posture,file and any metadata columns")
    p.add_argument("--out", type=Path, required=True, help="database folder to write")
    p.add_argument("--align", choices=("rigid", "none"), default="rigid",
                   help="rigid: remove each subject's head pose (computed on its neutral); none: keep coordinates")
    p.add_argument("--template", help="template name or folder the meshes are in (default: template/ beside the "
                                      "manifest, else the first mesh's topology)")
    p.set_defaults(handler=_db_import)

    p = commands.add_parser("export", help="write every shape as a mesh plus manifest.csv (re-importable)")
    p.add_argument("database", type=Path)
    p.add_argument("--out", type=Path, required=True, help="folder for the meshes, manifest.csv and template/, "
                                                           "written as a whole (an existing folder must be empty or "
                                                           "an earlier export, which is replaced)")
    p.add_argument("--format", default="ply", help="mesh file format: ply, obj, stl, off, vtk or vtp (default ply)")
    p.set_defaults(handler=_db_export)

    p = commands.add_parser("info", help="print a JSON summary of a database")
    p.add_argument("database", type=Path)
    p.set_defaults(handler=_db_info)

    p = commands.add_parser("model", help="build a PCA shape model and save it as .npz")
    p.add_argument("database", type=Path)
    p.add_argument("--components", type=arguments.components, default=50,
                   help="count, or variance fraction (default 50)")
    p.add_argument("--posture", action="append", help="only shapes of this posture (repeatable)")
    p.add_argument("--group", help="only subjects of this metadata group (the group column of the metadata)")
    p.add_argument("--out", type=Path, required=True, help="model file to write (.npz)")
    p.set_defaults(handler=_db_model)


def _check_database_out(out: Path) -> None:
    """Before any work: `out` can take a database (new, empty, or a database to replace, as FaceDatabase.save
    requires), and the staging folders that killed runs left beside it are removed."""
    from core.database import DatabaseError
    from core.safefile import refuse_foreign_folder
    from core.jsonfile import check_writable
    from core.safefile import remove_stale_staging

    refuse_foreign_folder(out, "database.json", "an Omote database", DatabaseError)
    if not out.exists():
        check_writable(out, "database folder", UsageError)
    remove_stale_staging(out.parent)


def _missing_subcommand(parser) -> int:
    raise UsageError(f"{_command_name(parser.prog)}a command is required (see {parser.prog} --help)")


def _db_import(args) -> int:
    from core.database import import_manifest
    from core.template import load_template

    _check_database_out(args.out)
    template = load_template(args.template) if args.template else None
    database = _run_job(import_manifest(args.manifest, align=args.align, template=template))
    database.save(args.out)
    print(f"wrote {args.out}: {database.n_shapes} shapes of {len(database.subject_ids)} subjects, "
          f"{database.n_vertices} vertices")
    return 0


def _db_export(args) -> int:
    from core.database import DatabaseError, FaceDatabase, export_database
    from core.safefile import refuse_foreign_folder
    from core.io import WRITE_SUFFIXES
    from core.jsonfile import check_writable

    # before anything is read or written: a bad --format or --out leaves nothing behind
    suffix = "." + args.format.lower().lstrip(".")
    if suffix not in WRITE_SUFFIXES:
        raise UsageError(f"db export: --format {args.format!r} is not a writable mesh format; writable: "
                         f"{', '.join(s.lstrip('.') for s in WRITE_SUFFIXES)}")
    refuse_foreign_folder(args.out, "manifest.csv", "an Omote export (no manifest.csv)", DatabaseError)
    if not args.out.exists():
        check_writable(args.out, "export folder", UsageError)
    database = FaceDatabase.load(args.database)
    export_database(database, args.out, suffix.lstrip("."))
    print(f"wrote {database.n_shapes} meshes and manifest.csv to {args.out}")
    return 0


def _db_info(args) -> int:
    from core.database import FaceDatabase

    _print_json(FaceDatabase.load(args.database).summary())
    return 0


def _db_model(args) -> int:
    from core.database import FaceDatabase
    from core.jsonfile import check_writable
    from core.pca import ShapeModel

    check_writable(args.out, "model file", UsageError)  # before any work
    database = FaceDatabase.load(args.database)
    rows = database.select(postures=args.posture, group=args.group)
    if len(rows) < 2:
        raise UsageError(f"only {len(rows)} shape(s) match the selection; a model needs at least 2")
    model = ShapeModel.from_shapes(database.shapes[rows], args.components)
    path = model.save(args.out)
    ratio = model.variance_ratio
    print(f"wrote {path}: {model.n_components} components from {model.n_samples} shapes, "
          f"{ratio.sum() * 100:.1f}% of the variance (first: {ratio[0] * 100:.1f}%)")
    return 0


# -- omote estimate --------------------------------------------------------------------------------------------------


def _add_estimate(subparsers) -> None:
    p = subparsers.add_parser("estimate", help="estimate the expressions of a neutral face from a database")
    p.add_argument("--db", type=Path, required=True, help="database folder")
    p.add_argument("--neutral", type=Path, required=True, help="neutral face mesh in the database's template topology")
    p.add_argument("--out", type=Path, required=True,
                   help="folder for <posture>.ply and estimate.json, written as a whole (an existing folder must be "
                        "empty or an earlier estimate, which is replaced)")
    p.add_argument("--components", type=arguments.components, default=50,
                   help="model components: a count, or a variance fraction such as 0.95")
    p.add_argument("--neighbours", type=arguments.positive_int, default=5, help="how many nearest subjects to combine")
    p.add_argument("--weights", type=arguments.weights, default="paper",
                   help="paper (0.50,0.25,0.10,0.10,0.05), uniform, inverse-distance, or a list like 0.6,0.4")
    p.add_argument("--metric", choices=("euclidean", "mahalanobis"), default="euclidean",
                   help="distance between neutrals in the model's coefficients")
    p.add_argument("--group", help="only neighbours of this metadata group (the group column of the metadata)")
    p.add_argument("--exclude", action="append", default=[], help="hold this subject out (repeatable)")
    p.add_argument("--keep-detail", action="store_true", help="add the estimated change to the input itself")
    p.set_defaults(handler=_estimate)


def _estimate(args) -> int:
    from core.database import FaceDatabase
    from core.estimate import check_estimate_folder, estimate_expressions, write_estimate
    from core.io import read_mesh

    check_estimate_folder(args.out)  # before any work: a bad --out fails at once
    database = FaceDatabase.load(args.db)
    neutral = read_mesh(args.neutral, weld=False)  # template topology: keep its vertex ids
    database.template.check_shape(neutral.vertices, f"{args.neutral}")
    result = estimate_expressions(
        database, neutral.vertices, args.components, args.exclude, n_neighbours=args.neighbours,
        weights=args.weights, metric=args.metric, group=args.group, keep_detail=args.keep_detail,
    )
    write_estimate(args.out, result, database.faces, {"database": str(args.db), "neutral": str(args.neutral)})
    names = ", ".join(f"{n.subject} ({n.weight:.2f})" for n in result.neighbours)
    print(f"wrote {len(result.postures)} postures to {args.out}; neighbours: {names}")
    return 0


# -- omote import-ict / synth-scan ----------------------------------------------------------------------------------


def _add_import_ict(subparsers) -> None:
    p = subparsers.add_parser("import-ict", help="sample a face database from the ICT-FaceKit model")
    p.add_argument("path", type=Path, help="the ICT-FaceKit folder (or its FaceXModel/)")
    p.add_argument("--subjects", type=arguments.positive_int, default=50,
                   help="how many identities to sample (default 50)")
    p.add_argument("--seed", type=arguments.seed, default=0, help="random seed, a whole number >= 0")
    p.add_argument("--style-correlation", type=arguments.fraction, default=0.5,
                   help="share of the expression-style variance explained by identity, in [0, 1] (default 0.5)")
    p.add_argument("--out", type=Path, required=True, help="database folder to write")
    p.set_defaults(handler=_import_ict)


def _import_ict(args) -> int:
    from core.synth.ict import import_ict, install_ict_template

    _check_database_out(args.out)
    database = _run_job(import_ict(args.path, args.subjects, args.seed, args.style_correlation))
    for line in database.provenance.get("warnings", []):
        print(f"omote: warning: {line}", file=sys.stderr)
    database.save(args.out)
    cached = install_ict_template(database.template)
    print(f"wrote {args.out}: {database.n_shapes} shapes of {len(database.subject_ids)} subjects, "
          f"{database.n_vertices} vertices; template 'ict' cached in {cached}")
    return 0


def _add_synth_scan(subparsers) -> None:
    p = subparsers.add_parser("synth-scan", help="simulate a raw scan of a face, with its ground truth")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--db", type=Path, help="database folder to take the face from (with --subject, --posture)")
    source.add_argument("--mesh", type=Path, help="a template-topology mesh to scan (with --template)")
    p.add_argument("--subject", help="subject id in --db")
    p.add_argument("--posture", default="neutral", help="posture in --db (default neutral)")
    p.add_argument("--template", default="default", help="template of --mesh: name or folder (default: default)")
    p.add_argument("--out", type=Path, required=True, help="scan mesh file to write (.ply)")
    p.add_argument("--truth", type=Path, required=True, help="truth JSON to write")
    p.add_argument("--unit", choices=("mm", "cm", "m"),
                   help="the scan's unit (default: from the seed: 0, 1, 2, 3, ... give mm, cm, m, mm, ...)")
    p.add_argument("--seed", type=arguments.seed, default=0, help="random seed of the noise, a whole number >= 0")
    p.add_argument("--clean", action="store_true", help="no noise, spikes, dropout holes or extra pieces")
    p.set_defaults(handler=_synth_scan)


def _synth_scan(args) -> int:
    from core.io import check_output_path, read_mesh, write_mesh
    from core.jsonfile import check_writable
    from core.synth.scan import synthesize_scan, unit_for_seed, write_scan_truth
    from core.template import load_template

    check_output_path(args.out)  # before any work: both outputs can be written
    check_writable(args.truth, "truth file", UsageError)
    if args.truth.resolve() == args.out.resolve():
        raise UsageError(f"synth-scan: --truth {args.truth} is the same file as --out")
    if args.db is not None:
        from core.database import FaceDatabase

        if not args.subject:
            raise UsageError("synth-scan --db needs --subject")
        database = FaceDatabase.load(args.db)
        template, vertices = database.template, database.shape(args.subject, args.posture)
    else:
        template = load_template(args.template)
        vertices = template.check_shape(read_mesh(args.mesh, weld=False).vertices, str(args.mesh))
    unit = args.unit or unit_for_seed(args.seed)
    scan = synthesize_scan(vertices, template, seed=args.seed, unit=unit, clean=args.clean)
    write_mesh(args.out, scan.mesh)
    write_scan_truth(args.truth, scan)
    print(f"wrote {args.out}: {scan.mesh.n_vertices} vertices, {scan.mesh.n_faces} triangles ({unit}"
          f"{'' if args.unit else ', from the seed'}, "
          f"pitch {scan.pixel_pitch_mm:.2f} mm); truth in {args.truth}")
    return 0


# -- omote clean, omote mesh info (scan import and cleanup) -----------------------------------------------------------


def _add_clean(subparsers) -> None:
    p = subparsers.add_parser("clean", help="clean a raw scan with a replayable pipeline; prints before/after stats "
                                            "and what each step changed")
    p.add_argument("scan", type=Path, help="scan file (ply, obj, stl, off, vtk, vtp, gltf, glb, wrl)")
    p.add_argument("--pipeline", type=Path, help="pipeline JSON (default: the built-in default pipeline)")
    p.add_argument("--out", type=Path, help="cleaned mesh to write, in millimetres (format from its suffix); never "
                                            "the scan file itself unless --in-place")
    p.add_argument("--in-place", action="store_true",
                   help="write the cleaned mesh over the scan file (in millimetres; its format from its suffix)")
    p.add_argument("--unit", choices=("auto", "mm", "cm", "m"), default="auto",
                   help="unit of the scan file (default auto: guessed from the size of a face)")
    p.add_argument("--landmarks", type=Path, metavar="JSON",
                   help='{"landmarks": {name: [x, y, z]}} in the scan file\'s unit: close_holes keeps the eyes and '
                        "mouth open, crop_to_head takes the face's frame from them")
    p.add_argument("--reconstruct", action="store_true",
                   help="a point cloud without faces: reconstruct a surface (screened Poisson) first")
    p.add_argument("--write-default-pipeline", type=Path, metavar="JSON",
                   help="write the default pipeline as JSON (to edit and pass to --pipeline) and exit")
    p.set_defaults(handler=_clean)


def _add_mesh(subparsers) -> None:
    mesh = subparsers.add_parser("mesh", help="inspect mesh files")
    commands = mesh.add_subparsers(dest="mesh_command", metavar="COMMAND", parser_class=_Parser)
    mesh.set_defaults(handler=lambda args: _missing_subcommand(mesh))
    p = commands.add_parser("info", help="statistics of a mesh file and the guess of its unit")
    p.add_argument("scan", type=Path)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(handler=_mesh_info)


def _clean_outputs(args) -> Path:
    """The mesh file `omote clean` writes, checked before any work: a writable format and folder, and neither it
    nor its texture files overwrite the scan or the scan's texture unless --in-place."""
    from core.io import READ_SUFFIXES, check_output_path, written_paths

    if args.out is None and not args.in_place:
        raise UsageError("clean: --out is required (or --in-place, or --write-default-pipeline)")
    out = args.scan if args.out is None else args.out
    check_output_path(out)
    from core.safefile import check_regular_file

    check_regular_file(args.scan, "mesh file", None, UsageError)  # a FIFO or device is named as such, at once
    if args.scan.suffix.lower() not in READ_SUFFIXES:
        raise UsageError(f"clean: {args.scan}: unknown mesh format {args.scan.suffix or '(no suffix)'!r}")
    inputs = [args.scan.resolve()] + [p.resolve() for p in args.scan.parent.glob(args.scan.stem + ".*")
                                      if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".mtl")]
    clashes = [p for p in written_paths(out, textured=True) if p.resolve() in inputs]
    if clashes and not args.in_place:
        raise UsageError(f"clean: writing {out} would overwrite {', '.join(str(p) for p in clashes)} (the "
                         "scan or its texture); choose another --out, or pass --in-place to replace the scan")
    return out


def _clean(args) -> int:
    from core.cleanup import Pipeline, default_pipeline
    from core.cleanup_changes import format_changes, run_pipeline_measured
    from core.io import UNIT_SCALES, write_mesh
    from core.meshstats import format_stats, mesh_stats

    if args.write_default_pipeline:
        default_pipeline().save(args.write_default_pipeline)
        print(f"wrote the default pipeline to {args.write_default_pipeline}")
        return 0
    out = _clean_outputs(args)
    pipeline = Pipeline.load(args.pipeline) if args.pipeline else default_pipeline()
    landmarks = None
    from core.io import read_scan_in_mm

    mesh, unit, guess = read_scan_in_mm(args.scan, args.unit, args.reconstruct)
    how = "given" if args.unit != "auto" else ("recorded" if guess.recorded else "guessed")
    print(f"unit: {unit} ({how}; {guess.reason})")
    if args.landmarks:
        from core.annotation import read_landmarks_json

        landmarks = read_landmarks_json(args.landmarks, unit)  # in the scan's unit (converted if it records another)
        landmarks = {name: position * UNIT_SCALES[unit] for name, position in landmarks.items()}
        from core.meshstats import points_off_surface

        off = points_off_surface(mesh, landmarks, "mm")
        if off:
            raise UsageError(f"{args.landmarks}: the landmarks do not belong on {args.scan}: {off}")
    for warning in mesh.metadata.get("warnings", []):
        print(f"warning: {warning}")
    measured = _run_job(run_pipeline_measured(mesh, pipeline, landmarks))
    cleaned = measured.mesh
    print(format_stats({"before": mesh_stats(mesh), "after": mesh_stats(cleaned)}))
    print(f"largest vertex displacement {measured.total.max_displacement_mm:.3f} mm (mean "
          f"{measured.total.mean_displacement_mm:.4f} mm); area removed {measured.total.area_removed_mm2:.1f} mm^2, "
          f"added {measured.total.area_added_mm2:.1f} mm^2")
    print(format_changes(measured))
    cleaned = dataclasses.replace(cleaned, metadata={**cleaned.metadata, "unit": "mm"})  # recorded in the file
    write_mesh(out, cleaned)
    print(f"wrote {out} ({len(pipeline.steps)} steps: {', '.join(s.kind for s in pipeline.steps)})")
    return 0


def _mesh_info(args) -> int:
    from core.io import guess_unit, read_mesh, to_millimetres
    from core.meshstats import format_stats, mesh_stats

    mesh = read_mesh(args.scan, allow_point_cloud=True)
    guess = guess_unit(mesh)
    stats = mesh_stats(to_millimetres(mesh, guess.unit))  # sizes shown in mm, reading the file in the guessed unit
    if args.json:
        _print_json({"file": str(args.scan), "stats_mm": stats.as_dict(), "has_uv": mesh.uv is not None,
                     "has_colors": mesh.colors is not None, "has_texture": mesh.texture is not None,
                     "unit_guess": {"unit": guess.unit, "scale_to_mm": guess.scale_to_mm, "reason": guess.reason,
                                    "confident": guess.confident},
                     "warnings": mesh.metadata.get("warnings", [])})
        return 0
    print(f"{args.scan}: {'point cloud' if mesh.is_point_cloud else 'mesh'}"
          f"{', uv' if mesh.uv is not None else ''}{', texture' if mesh.texture is not None else ''}"
          f"{', vertex colours' if mesh.colors is not None else ''}")
    print(f"unit: {guess.unit} (guessed; {guess.reason})")
    print(format_stats({f"file read as {guess.unit}": stats}))
    return 0


# -- omote demo (opens the desktop app) -------------------------------------------------------------------------------


DEMO_VIEWS = ("database", "review", "estimate", "animate", "evaluate")
DEMO_COLOURINGS = ("plain", "displacement", "error")


def _add_demo(subparsers) -> None:
    p = subparsers.add_parser("demo", help="open the desktop app on the generated demo database")
    p.add_argument("--screenshot", type=Path, metavar="PNG", default=argparse.SUPPRESS,
                   help="save the window as PNG once everything is loaded and rendered, then exit")
    p.add_argument("--size", metavar="WxH", default=argparse.SUPPRESS, help="window size, e.g. 1600x1000")
    p.add_argument("--view", choices=DEMO_VIEWS, default=argparse.SUPPRESS,
                   help="the panel to show once the demo is open (default database); estimate and animate hold out "
                        "the demo's first subject and estimate its eight postures from its neutral")
    p.add_argument("--colouring", choices=DEMO_COLOURINGS, default=argparse.SUPPRESS,
                   help="with --view estimate: plain faces, or a heat map (mm) of the displacement from the neutral "
                        "or of the error against the held-out subject's true postures")
    p.add_argument("--photo", type=Path, metavar="IMAGE", default=argparse.SUPPRESS,
                   help="with --view estimate: estimate from the face in this photograph instead of a subject")
    p.add_argument("--batch", type=Path, metavar="DIR", default=argparse.SUPPRESS,
                   help="with --view review: the batch folder (omote batch --out) to open in the Review panel")
    p.set_defaults(handler=None, desktop=True)


# -- omote evaluate --------------------------------------------------------------------------------------------------


def _add_evaluate(subparsers) -> None:
    from core.evaluate import DEFAULT_COMPONENT_SWEEP, DEFAULT_COMPONENTS, DEFAULT_NEIGHBOUR_SWEEP, METHODS

    p = subparsers.add_parser(
        "evaluate", help="leave-one-subject-out accuracy of the estimator against baselines",
        description="Hold out each subject in turn, rebuild the model from the rest, estimate its postures from its "
                    "neutral and compare with the truth. Writes report.json, report.md and PNG plots.",
    )
    p.add_argument("database", type=Path)
    p.add_argument("--out", type=Path, required=True, help="folder for the report")
    p.add_argument("--methods", nargs="+", default=list(METHODS), metavar="METHOD",
                   help=f"methods to compare (default all): {', '.join(METHODS)}")
    p.add_argument("--components", type=arguments.positive_int, default=None,
                   help=f"components for the method tables (default {DEFAULT_COMPONENTS}, or fewer when the held-out "
                        "models have fewer)")
    p.add_argument("--neighbours", type=arguments.positive_int, default=5, help="neighbours for the k-NN methods")
    p.add_argument("--components-sweep", type=arguments.int_list, default=list(DEFAULT_COMPONENT_SWEEP),
                   metavar="K,K,...",
                   help="component counts for the sweep (paper method; counts over a held-out model's size are "
                        "skipped)")
    p.add_argument("--neighbours-sweep", type=arguments.int_list, default=None, metavar="N,N,...",
                   help="neighbour counts for the sweep (inverse-distance k-NN) (default "
                        f"{','.join(map(str, DEFAULT_NEIGHBOUR_SWEEP))}, without the counts over what the database "
                        "holds)")
    p.add_argument("--subjects", nargs="+", help="hold out only these subjects (default all)")
    p.set_defaults(handler=_evaluate)


def _evaluate(args) -> int:
    from core.database import FaceDatabase
    from core.evaluate import evaluate, evaluation_defaults, write_report

    database = FaceDatabase.load(args.database)
    components, neighbour_sweep, notes = evaluation_defaults(database, args.components, args.neighbours_sweep)

    def announce() -> None:  # once the arguments are accepted, so that a bad one still gives a single error line
        if notes:
            print(f"omote: note: defaults fitted to this small database: {'; '.join(notes)}", file=sys.stderr)
        if not sys.stderr.isatty():
            print(f"evaluating {len(database.subject_ids)} subjects ...", file=sys.stderr)

    report = _run_job(_after_checks(evaluate(
        database, args.methods, components, args.neighbours, args.components_sweep, neighbour_sweep, args.subjects,
    ), announce))
    written = write_report(report, args.out, database)
    best = min(report.methods, key=lambda name: report.methods[name]["overall"].mean_mm)
    print(f"wrote {len(written)} files to {args.out}; best: {best} "
          f"({report.methods[best]['overall'].mean_mm:.3f} mm mean error)")
    return 0


# -- omote synth, omote template (generic mesh and synthetic databases) -------------------------------------------


def _add_synth(subparsers) -> None:
    p = subparsers.add_parser("synth", help="generate a synthetic face database (identities x nine postures)")
    p.add_argument("--subjects", type=arguments.positive_int, default=187, help="how many subjects (default 187)")
    p.add_argument("--seed", type=arguments.seed, default=0, help="random seed (default 0)")
    p.add_argument("--style-correlation", type=arguments.fraction, default=None,
                   help="how much posture amplitudes follow the subject's shape, in [0, 1] (default 0.7)")
    p.add_argument("--style-noise", type=arguments.fraction, default=None,
                   help="log-SD of posture amplitudes (default 0.25)")
    p.add_argument("--out", type=Path, required=True, help="database folder to write")
    p.set_defaults(handler=_synth)


def _synth(args) -> int:
    from core.synth import generate

    _check_database_out(args.out)
    options = {}
    if args.style_correlation is not None:
        options["style_correlation"] = args.style_correlation
    if args.style_noise is not None:
        options["style_noise"] = args.style_noise
    database = _run_job(generate.generate_database_job(args.subjects, args.seed, **options))
    database.save(args.out)
    print(f"wrote {len(database.subject_ids)} subjects x {len(database.posture_names)} postures "
          f"({database.n_vertices} vertices) to {args.out}")
    return 0


def _add_template(subparsers) -> None:
    template = subparsers.add_parser("template", help="inspect and export generic meshes (templates)")
    template.set_defaults(handler=lambda args: _missing_subcommand(template))
    commands = template.add_subparsers(dest="template_command", metavar="COMMAND", parser_class=_Parser)
    p = commands.add_parser("info", help="print a JSON summary of a template")
    p.add_argument("name", nargs="?", default="default", help="template name or folder (default: default)")
    p.set_defaults(handler=_template_info)
    p = commands.add_parser("export", help="write a template folder (template.json + template.ply)")
    p.add_argument("name", help="template name or folder")
    p.add_argument("--out", type=Path, required=True, help="folder to write")
    p.set_defaults(handler=_template_export)


def _template_info(args) -> int:
    from core.synth.generic_mesh import template_summary
    from core.template import load_template

    _print_json(template_summary(load_template(args.name)))
    return 0


def _template_export(args) -> int:
    from core.template import load_template

    template = load_template(args.name)
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"template export: {args.out} exists and is not a folder")
    template.save(args.out)
    print(f"wrote template {template.name!r} ({template.n_vertices} vertices) to {args.out}")
    return 0


# -- registration ----------------------------------------------------------------------------------------------------
# Each add function below adds one top-level subcommand. Add new ones here, in the workflow's order.

# -- omote fit ------------------------------------------------------------------------------------------------------


def _add_fit(subparsers) -> None:
    p = subparsers.add_parser("fit", help="fit the template to an annotated scan; writes the fit and a report")
    p.add_argument("scan", type=Path, help="scan file (raw or cleaned; any pose, unit mm/cm/m)")
    p.add_argument("--annotations", type=Path, required=True,
                   help="annotation JSON: an Omote annotation file (core.annotation), or the simple form "
                        '{"landmarks": {name: [x, y, z]}, "lines": {name: [[x, y, z], ...]}} in scan coordinates')
    p.add_argument("--template", default="default", help="template name or folder (default: default)")
    p.add_argument("--frame", choices=("template", "scan"), default="template",
                   help="frame of the written fit: the template's, in mm, the scan's pose removed (default), or the "
                        "scan's own frame and unit")
    p.add_argument("--unit", choices=("auto", "mm", "cm", "m"), default="auto",
                   help="unit of the scan (default auto: from the landmarks' scale, checked against the scan's size)")
    p.add_argument("--partial", action="store_true",
                   help="require no particular landmark or line (statues, dolls): fit with what is annotated")
    p.add_argument("--model", default="none", metavar="DB",
                   help="statistical shape prior: 'none' (default), a database folder in the template's topology "
                        "(not holding the scanned subject, for a fair measure), or 'auto' (the demo database's prior "
                        "for the default template, only if the demo database is already cached)")
    p.add_argument("--out", type=Path, required=True, help="fitted mesh to write (format from its suffix)")
    p.add_argument("--report", type=Path, help="report JSON to write (surface distances both ways, the scan points "
                                               "left out and why, line errors, the QA verdict, transform, stage "
                                               "times)")
    p.set_defaults(handler=_fit)


def _read_fit_annotations(path: Path, scan, template):
    """(landmarks, lines, closed openings, confidence) in scan coordinates from an Omote annotation file or the
    simple JSON form (which may also give "closed_openings": ["mouth", ...] and "confidence": {name: 0..1})."""
    from core.jsonfile import read_json

    spec = read_json(path, "annotation file", UsageError)
    if isinstance(spec, dict) and spec.get("format") == "omote-annotation":
        from core.annotation import curves, load_annotation

        annotation = load_annotation(path, template, scan)
        landmarks = {name: point.position for name, point in annotation.landmarks.items()}
        return landmarks, curves(scan, annotation, template), annotation.closed_openings, annotation.confidence
    if not isinstance(spec, dict) or not isinstance(spec.get("landmarks"), dict):
        raise UsageError(f'{path}: expected an Omote annotation or {{"landmarks": {{...}}, "lines": {{...}}}}')
    lines = spec.get("lines") or {}
    if not isinstance(lines, dict):
        raise UsageError(f'{path}: "lines" must map line names to lists of [x, y, z] points')
    closed = spec.get("closed_openings") or []
    if not isinstance(closed, list) or not all(isinstance(name, str) for name in closed):
        raise UsageError(f'{path}: "closed_openings" must be a list of opening names (mouth, eye_left, eye_right)')
    from core.template import checked_confidence

    return spec["landmarks"], lines, tuple(closed), checked_confidence(spec.get("confidence"), UsageError)


def _fit(args) -> int:
    from core.fitting import FitOptions, fit_job
    from core.io import guess_unit, read_mesh
    from core.template import load_template

    _check_fit_outputs(args)  # before any work: a bad --out or --report fails at once, leaving nothing
    template = load_template(args.template)
    scan = read_mesh(args.scan)
    landmarks, lines, closed, confidence = _read_fit_annotations(args.annotations, scan, template)
    required = dict(required_landmarks=(), required_lines=()) if args.partial else {}
    options = FitOptions(unit=None if args.unit == "auto" else args.unit, closed_openings=closed,
                         confidence=confidence, **required)
    from core.assist import shape_prior_from_option
    from core.fit_review import set_aside_summary
    from core.fitting import FittingError

    model, used = _run_job(shape_prior_from_option(args.model, template, FittingError))
    result = _run_job(fit_job(scan, template, landmarks, lines, options, model))
    guess = guess_unit(scan)
    report = {"scan": str(args.scan), "template": template.name, "frame": args.frame, **result.report,
              "unit_guess_from_size": guess.unit, "shape_prior": used}
    _write_fit_outputs(args, result.mesh(args.frame), report)
    note = "" if guess.unit == result.unit else f" (the scan's size suggests {guess.unit}: check the landmarks)"
    qa = result.report["qa"]
    print(f"wrote {args.out} ({args.frame} frame): QA {qa['verdict']}"
          + (f" ({'; '.join(qa['reasons'])})" if qa["reasons"] else "")
          + f"; surface distance mean {result.report['surface_distance_mean_mm']:.3f} mm, p95 "
          f"{result.report['surface_distance_p95_mm']:.3f} mm; scan unit {result.unit}{note}; "
          f"{sum(result.timings.values()):.1f} s; shape prior: {used}" + set_aside_summary(result.report, ". "))
    return 0


def _check_fit_outputs(args) -> None:
    from core.io import check_output_path
    from core.jsonfile import check_writable

    check_output_path(args.out)  # what write_mesh checks: a writable format in an existing, writable folder
    if args.report is not None:
        check_writable(args.report, "report file", UsageError)
        if args.report.resolve() == args.out.resolve():
            raise UsageError(f"fit: --report {args.report} is the same file as --out")


def _write_fit_outputs(args, mesh, report: dict) -> None:
    """The fitted mesh and the report, or neither: the report is written beside its target first and renamed into
    place once the mesh is written (a failure removes what this command wrote)."""
    from core.io import write_mesh
    from core.jsonfile import dumps
    from core.safefile import atomic_file

    if args.report is None:
        write_mesh(args.out, mesh)
        return
    with atomic_file(args.report) as staging:
        staging.write_text(dumps(report, indent=2), encoding="utf-8")
        write_mesh(args.out, mesh)


from core.assist import add_annotate_command as _add_annotate  # noqa: E402
from core.batch import add_batch_command as _add_batch  # noqa: E402
from core.landmarks import add_landmarks_command as _add_landmarks  # noqa: E402
from core.photo import add_photo_command as _add_photo  # noqa: E402

COMMANDS: list[Callable] = [
    _add_demo,
    _add_synth,
    _add_template,
    _add_import_ict,
    _add_synth_scan,
    _add_mesh,
    _add_clean,
    _add_landmarks,
    _add_annotate,
    _add_fit,
    _add_batch,
    _add_db,
    _add_estimate,
    _add_evaluate,
    _add_photo,
]


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="omote",
        description="Omote: 3D face-shape research. With no command, opens the desktop app.",
    )
    parser.add_argument("--version", action="version", version=f"omote {__import__('core').__version__}")
    parser.add_argument("--screenshot", type=Path, metavar="PNG",
                        help="desktop app: open, render, save the window as PNG and exit")
    parser.add_argument("--size", metavar="WxH", help="desktop app: window size, e.g. 1600x1000")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for add in COMMANDS:
        add(subparsers)
    return parser


def parse(argv: Sequence[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))


def wants_desktop(args: argparse.Namespace) -> bool:
    """True when the arguments ask for the desktop app (no command, or a command that opens it)."""
    return getattr(args, "handler", None) is None or bool(getattr(args, "desktop", False))


def run(args: argparse.Namespace, desktop: Callable[[argparse.Namespace], int] | None = None) -> int:
    if wants_desktop(args):
        if desktop is None:
            raise UsageError("the desktop app is not available here; see `omote --help` for the commands")
        return int(desktop(args) or 0)
    return int(args.handler(args) or 0)


EXIT_INTERNAL_ERROR = 1
EXIT_USER_ERROR = 2
EXIT_CLOSED_PIPE = 141  # 128 + SIGPIPE, as a shell reports a command killed by a closed pipe


def main(argv: Sequence[str] | None = None, desktop: Callable[[argparse.Namespace], int] | None = None) -> int:
    """Entry point of `omote`; returns the exit code.

    Whatever happens, stderr gets at most one line: ``omote: error: <what>`` and exit code 2 for a user error (a bad
    argument or file, too little memory for the input), ``omote: error: internal error (...)`` and exit code 1 for a
    bug, its traceback written to a log file (:func:`internal_error_log`), never to the terminal. A closed stdout
    (``omote db info DB | head -2``) ends the command quietly, as git does (exit code 141).

    desktop : opens the desktop app for the parsed arguments (given by ``gui.launch``; core never imports Qt).
    """
    try:
        with warnings.catch_warnings():  # numpy's RuntimeWarnings (overflow, invalid value) are not for the terminal
            warnings.simplefilter("ignore", RuntimeWarning)
            code = run(parse(argv), desktop)
        sys.stdout.flush()  # here, so that a closed pipe is seen below and not at the interpreter's exit
        return code
    except OmoteError as error:
        return _error_line(str(error), EXIT_USER_ERROR)
    except OSError as error:  # a path the user gave cannot be read or written (a file where a folder is needed, ...)
        if _stdout_closed(error):
            return _closed_pipe()
        where = f"{error.filename}: " if error.filename else ""
        return _error_line(f"{where}{error.strerror or error}", EXIT_USER_ERROR)
    except MemoryError:
        return _error_line("not enough memory for this input (use a smaller input or raise a limit)", EXIT_USER_ERROR)
    except RecursionError:
        return _error_line("the input is nested too deeply", EXIT_USER_ERROR)
    except KeyboardInterrupt:
        print("omote: interrupted", file=sys.stderr)
        return 130
    except SystemExit as exit_:  # --help and --version exit 0 through argparse
        return int(exit_.code or 0)
    except Exception as error:  # noqa: BLE001 - a bug: one line here, the traceback in the log
        log = internal_error_log(error)
        detail = " ".join(str(error).split())[:300]
        where = f"the traceback is in {log}" if log is not None else "no log could be written"
        return _error_line(f"internal error ({type(error).__name__}: {detail}); {where}", EXIT_INTERNAL_ERROR)


def _error_line(message: str, code: int) -> int:
    try:
        print(f"omote: error: {message}", file=sys.stderr)
    except (OSError, ValueError):
        pass
    return code


def _stdout_closed(error: OSError) -> bool:
    """Whether `error` is stdout's reader having gone away (and not a broken pipe to some other process, which is
    an error like any other)."""
    import errno
    import select

    if not (isinstance(error, BrokenPipeError) or error.errno == errno.EPIPE):
        return False
    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0))
    except (OSError, ValueError, AttributeError):  # no real stdout (captured): take the broken pipe as stdout's
        return True


def _closed_pipe() -> int:
    """The reader of stdout went away: point stdout at /dev/null so that the interpreter's final flush is silent."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):
        pass
    return EXIT_CLOSED_PIPE


def internal_error_log(error: BaseException) -> Path | None:
    """Append `error`'s traceback to ``<cache dir>/logs/errors.log`` (``OMOTE_CACHE_DIR`` respected); its path,
    or None when no log can be written."""
    import time
    import traceback

    from core.resources import cache_dir

    try:
        log = cache_dir() / "logs" / "errors.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "a", encoding="utf-8") as stream:
            stream.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} omote {' '.join(sys.argv[1:])}\n")
            stream.write("".join(traceback.format_exception(type(error), error, error.__traceback__)))
        return log
    except Exception:  # noqa: BLE001 - the log is best effort; the one error line is printed anyway
        return None


if __name__ == "__main__":
    sys.exit(main())
