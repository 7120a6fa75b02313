"""Hostile input, round two (issue 15, items 4, 5, 11 and the CLI's help; issue 19's doubled prefix): every input
below ends as one ``omote: error:`` line and the exit code of its class, never a traceback, a hang or a warning.

Each case calls ``core.cli.main`` in-process (under an alarm, so that a read that would block fails the test instead
of hanging it); the closed pipe runs the real command in a subprocess.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from core import cli
from core.io import write_mesh
from core.mesh import Mesh
from core.template import load_template
from tests.core.helpers import grid_template, random_database
from tests.core.test_db_hostile import answers_within as _alarm  # fails a blocked read instead of hanging

REPO = Path(__file__).resolve().parents[2]
DEEP = "[" * 100_000 + "]" * 100_000
HUGE_INT = "1" + "0" * 5000
PIPELINE_HEAD = '{"format": "omote-cleanup-pipeline", "version": 1, "steps": [{"step": "isotropic_remesh", '


def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    with _alarm(60), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    runtime = [w for w in caught if issubclass(w.category, RuntimeWarning)]
    assert not runtime, f"{argv}: RuntimeWarning(s) reached the terminal: {[str(w.message) for w in runtime]}"
    return code, out, err


def _one_error_line(code: int, err: str, argv, expected_code: int = 2, says: str | None = None) -> str:
    assert code == expected_code, f"{argv}: exit code {code}, stderr {err!r}"
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"{argv}: {len(lines)} lines on stderr:\n{err}"
    assert lines[0].startswith("omote: error: "), lines[0]
    assert not lines[0].startswith("omote: error: omote"), f"doubled prefix: {lines[0]!r}"
    assert len(lines[0]) < 600, f"the error line is {len(lines[0])} characters long"
    if says is not None:
        assert says in lines[0], f"{argv}: {says!r} not in {lines[0]!r}"
    return lines[0]


@pytest.fixture(scope="module")
def hostile(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("hostile")
    f = {"root": root}
    template = grid_template()
    f["scan"] = write_mesh(root / "scan.ply", Mesh(template.vertices, template.faces))
    f["db"] = random_database(n_subjects=4).save(root / "db")
    f["deep"] = root / "deep.json"
    f["deep"].write_text(DEEP)
    f["deep_landmarks"] = root / "deep_landmarks.json"
    f["deep_landmarks"].write_text('{"landmarks": ' + DEEP + "}")
    f["huge_int"] = root / "huge_int.json"
    f["huge_int"].write_text('{"landmarks": {"nose_tip": [' + HUGE_INT + ", 0, 0]}}")
    f["pipeline_huge_int"] = root / "pipeline_huge_int.json"
    f["pipeline_huge_int"].write_text(PIPELINE_HEAD + '"target_edge_mm": ' + HUGE_INT + "}]}")
    f["pipeline_10e400"] = root / "pipeline_10e400.json"
    f["pipeline_10e400"].write_text(PIPELINE_HEAD + '"iterations": 1' + "0" * 400 + "}]}")
    f["pipeline_1e400"] = root / "pipeline_1e400.json"
    f["pipeline_1e400"].write_text(PIPELINE_HEAD + '"target_edge_mm": 1e400}]}')
    f["fifo"] = root / "fifo.json"
    os.mkfifo(f["fifo"])
    default = load_template("default")
    names = list(default.landmarks)
    positions = {name: template.vertices[k % template.n_vertices].tolist() for k, name in enumerate(names)}
    for key, landmarks in {
        "strings": {name: ["a", "b", "c"] for name in names},
        "text": {name: "1, 2, 3" for name in names},
        "nested": {name: {"x": 1} for name in names},
        "ragged": {name: [1, [2, 3], 4] for name in names},
        "nan": {name: [float("nan"), 0, 0] for name in names},
        "times_1e300": {name: [c * 1e300 for c in p] for name, p in positions.items()},
        "big_int": {name: [10**400, 0, 0] for name in names},
        "one_point": {name: [1.0, 2.0, 3.0] for name in names},
        "collinear": {name: [10.0 * (k % 5), 10.0 * (k % 5), 0.0] for k, name in enumerate(names)},  # scan vertices
        "far_off_the_scan": {**positions, names[0]: [5e5, 0.0, 0.0]},
    }.items():
        f[f"partial_{key}"] = root / f"partial_{key}.json"
        f[f"partial_{key}"].write_text(json.dumps({"landmarks": landmarks}))
    for key, lines in {"line_at_one_place": {"mouth": [[5.0, 5.0, 0.0]] * 3},
                       "line_far_off": {"jaw": [[1e8, 0.0, 0.0], [1e8, 1.0, 0.0]]}}.items():
        f[f"partial_{key}"] = root / f"partial_{key}.json"
        f[f"partial_{key}"].write_text(json.dumps({"landmarks": positions, "lines": lines}))
    scan_mesh = Mesh(template.vertices, template.faces)
    point = {"face": 0, "barycentric": [1, 0, 0], "position": [0, 0, 0]}
    base = {"format": "omote-annotation", "version": 1, "template": "default",
            "scan": {"id": 1, "n_faces": scan_mesh.n_faces}, "landmarks": {"nose_tip": point}, "lines": {}}
    for key, text in {
        "face_1e400": json.dumps(base).replace('"face": 0', '"face": 1e400'),
        "scan_id_1e400": json.dumps(base).replace('"id": 1', '"id": 1e400'),
        "n_faces_1e400": json.dumps(base).replace(f'"n_faces": {scan_mesh.n_faces}', '"n_faces": 1e400'),
        "face_huge_int": json.dumps(base).replace('"face": 0', f'"face": {HUGE_INT}'),
        "bary_10e400": json.dumps(base).replace('"barycentric": [1, 0, 0]',
                                                '"barycentric": [1' + "0" * 400 + ", 0, 0]"),
        "deep": json.dumps(base).replace('"lines": {}', '"lines": ' + DEEP),
    }.items():
        f[f"annotation_{key}"] = root / f"annotation_{key}.json"
        f[f"annotation_{key}"].write_text(text)
    return f


def _hostile_cases(f: dict[str, Path]) -> list[tuple[str, list, str | None]]:
    """(name, argv, what the error line must say)."""
    out = f["root"] / "out"
    scan = f["scan"]
    fit = ["fit", scan, "--out", out.with_suffix(".ply"), "--annotations"]
    clean = ["clean", scan, "--out", out.with_suffix(".ply")]
    annotate = ["annotate", scan, "--out", out.with_suffix(".json"), "--landmarks"]
    cases = [
        ("deep annotation", fit + [f["deep"]], "nested too deeply"),
        ("deep annotation (omote format)", fit + [f["annotation_deep"]], "nested too deeply"),
        ("deep pipeline", clean + ["--pipeline", f["deep"]], "nested too deeply"),
        ("deep landmarks (clean)", clean + ["--landmarks", f["deep_landmarks"]], "nested too deeply"),
        ("deep landmarks (annotate)", annotate + [f["deep_landmarks"]], "nested too deeply"),
        ("5000-digit int, annotation", fit + [f["huge_int"]], "huge_int.json"),
        ("5000-digit int, landmarks", clean + ["--landmarks", f["huge_int"]], "huge_int.json"),
        ("5000-digit int, pipeline", clean + ["--pipeline", f["pipeline_huge_int"]], "pipeline_huge_int.json"),
        ("pipeline value 10^400", clean + ["--pipeline", f["pipeline_10e400"]], "too large"),
        ("pipeline value 1e400", clean + ["--pipeline", f["pipeline_1e400"]], "finite"),
        ("synth-scan --seed -1", ["synth-scan", "--db", f["db"], "--subject", "S000", "--out", out.with_suffix(".ply"),
                                  "--truth", out.with_suffix(".json"), "--seed", "-1"], "synth-scan: argument --seed"),
        ("synth --seed -1", ["synth", "--seed", "-1", "--out", out], "synth: argument --seed"),
        ("synth --seed of 5000 digits", ["synth", "--seed", HUGE_INT, "--out", out], "5001 characters"),
        ("import-ict --seed 2**200", ["import-ict", f["root"], "--seed", str(2**200), "--out", out],
         "import-ict: argument --seed"),
        ("/dev/zero as pipeline", clean + ["--pipeline", "/dev/zero"], "not a regular file"),
        ("/dev/zero as landmarks", clean + ["--landmarks", "/dev/zero"], "not a regular file"),
        ("/dev/zero as annotation", fit + ["/dev/zero"], "not a regular file"),
        ("/dev/zero as annotate landmarks", annotate + ["/dev/zero"], "not a regular file"),
        ("FIFO as pipeline", clean + ["--pipeline", f["fifo"]], "not a regular file"),
        ("FIFO as landmarks", clean + ["--landmarks", f["fifo"]], "not a regular file"),
        ("FIFO as annotation", fit + [f["fifo"]], "not a regular file"),
        ("FIFO as annotate landmarks", annotate + [f["fifo"]], "not a regular file"),
    ]
    for key in ("face_1e400", "scan_id_1e400", "n_faces_1e400", "face_huge_int", "bary_10e400"):
        cases.append((f"annotation {key}", fit + [f[f"annotation_{key}"]], f"annotation_{key}.json"))
    for key, says in (("strings", "landmark"), ("text", "landmark"), ("nested", "landmark"), ("ragged", "landmark"),
                      ("nan", "NaN"), ("times_1e300", "beyond any scan"), ("big_int", "landmark"),
                      ("one_point", "of one another"), ("collinear", "on one line"), ("far_off_the_scan", "another unit"),
                      ("line_at_one_place", "has no length"), ("line_far_off", "another unit")):
        cases.append((f"fit --partial {key}", fit + [f[f"partial_{key}"], "--partial"], says))
    return cases


CASE_NAMES = [name for name, _, _ in _hostile_cases(collections.defaultdict(lambda: Path("/unused")))]


@pytest.mark.parametrize("name", CASE_NAMES)
def test_hostile_input_is_one_line(name, hostile, capsys):
    argv, says = next((argv, says) for case, argv, says in _hostile_cases(hostile) if case == name)
    code, _, err = _run(argv, capsys)
    _one_error_line(code, err, name, 2, says)
    assert not (hostile["root"] / "out.ply").exists(), f"{name}: an output was written"


def test_landmark_reader_refuses_a_fifo_at_once(hostile):
    from core.annotation import AnnotationError, read_landmarks_json

    with _alarm(10), pytest.raises(AnnotationError, match="not a regular file"):
        read_landmarks_json(hostile["fifo"])


def test_every_annotation_reader_refuses_a_fifo_and_a_device(hostile):
    from core.annotation import AnnotationError, import_pp, import_slicer, load_annotation

    template = grid_template()
    scan = Mesh(template.vertices, template.faces)
    readers = {"omote": lambda path: load_annotation(path, None, scan),
               "meshlab .pp": lambda path: import_pp(path, scan, template),
               "slicer": lambda path: import_slicer(path, scan, template)}
    for name, read in readers.items():
        for path in (hostile["fifo"], Path("/dev/zero")):
            with _alarm(10), pytest.raises(AnnotationError, match="not a regular file"):
                read(path)
    deep = hostile["root"] / "deep.pp"
    deep.write_text("<PickedPoints>" + "<a>" * 100_000 + "</a>" * 100_000 + "</PickedPoints>")
    with _alarm(30):
        try:
            import_pp(deep, scan, template)
        except AnnotationError:
            pass  # refused, or read (no point in it): either way no RecursionError


def test_pipeline_reader_refuses_a_fifo_and_a_device(hostile):
    from core.cleanup import Pipeline, PipelineError

    for path in (hostile["fifo"], Path("/dev/zero")):
        with _alarm(10), pytest.raises(PipelineError, match="not a regular file"):
            Pipeline.load(path)


# -- the catch-all: a bug is one line, its traceback in a log ---------------------------------------------------------


def _failing_handler(exception: BaseException):
    def handler(args):
        raise exception
    return handler


def test_unexpected_exception_is_one_line_with_a_log(monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("OMOTE_CACHE_DIR", str(tmp_path / "cache"))
    parser = cli.build_parser()
    args = parser.parse_args(["db", "info", "x"])
    args.handler = _failing_handler(ZeroDivisionError("float division by zero"))
    monkeypatch.setattr(cli, "parse", lambda argv: args)
    code, _, err = _run(["db", "info", "x"], capsys)
    line = _one_error_line(code, err, "bug", 1, "internal error (ZeroDivisionError")
    log = Path(line.rsplit(" ", 1)[1])
    assert log.is_file() and str(tmp_path) in str(log)
    text = log.read_text()
    assert "Traceback" in text and "float division by zero" in text and "handler" in text


def test_unwritable_log_still_gives_one_line(monkeypatch, capsys, tmp_path):
    (tmp_path / "a_file").write_text("x")
    monkeypatch.setenv("OMOTE_CACHE_DIR", str(tmp_path / "a_file" / "cache"))
    args = cli.build_parser().parse_args(["db", "info", "x"])
    args.handler = _failing_handler(KeyError("x"))
    monkeypatch.setattr(cli, "parse", lambda argv: args)
    code, _, err = _run(["db", "info", "x"], capsys)
    _one_error_line(code, err, "bug, no log", 1, "no log could be written")


def test_interrupt_is_one_line(monkeypatch, capsys):
    args = cli.build_parser().parse_args(["db", "info", "x"])
    args.handler = _failing_handler(KeyboardInterrupt())
    monkeypatch.setattr(cli, "parse", lambda argv: args)
    code, _, err = _run(["db", "info", "x"], capsys)
    assert code == 130 and err == "omote: interrupted\n"


@pytest.mark.parametrize("exception, says", [
    (MemoryError(), "not enough memory"),
    (RecursionError("maximum recursion depth exceeded"), "nested too deeply"),
    (ValueError("x" * 5000), "internal error (ValueError"),
    (OverflowError("int too large"), "internal error (OverflowError"),
])
def test_every_exception_class_is_one_line(exception, says, monkeypatch, capsys):
    args = cli.build_parser().parse_args(["db", "info", "x"])
    args.handler = _failing_handler(exception)
    monkeypatch.setattr(cli, "parse", lambda argv: args)
    code, _, err = _run(["db", "info", "x"], capsys)
    _one_error_line(code, err, type(exception).__name__, 1 if "internal" in says else 2, says)


def test_runtime_warnings_do_not_reach_the_terminal(monkeypatch, capsys):
    def noisy(args):
        with np.errstate(all="warn"):
            value = np.float64(1e308) * 10 - np.float64(1e308) * 10
            np.log(np.zeros(3))
        print(f"value {value}")
        return 0

    args = cli.build_parser().parse_args(["db", "info", "x"])
    args.handler = noisy
    monkeypatch.setattr(cli, "parse", lambda argv: args)
    code, out, err = _run(["db", "info", "x"], capsys)  # _run fails on a RuntimeWarning
    assert code == 0 and err == "" and "value nan" in out


# -- closed pipe, JSON output ---------------------------------------------------------------------------------------


def test_closed_stdout_exits_quietly(hostile):
    """`omote db info DB | head -0`: the reader is gone before the command writes; no error line, exit 141."""
    read, write = os.pipe()
    os.close(read)
    try:
        result = subprocess.run([sys.executable, "-m", "core.cli", "db", "info", str(hostile["db"])], stdout=write,
                                stderr=subprocess.PIPE, text=True, timeout=120, cwd=REPO,
                                env={**os.environ, "PYTHONPATH": str(REPO)})
    finally:
        os.close(write)
    assert result.stderr == "", result.stderr
    assert result.returncode == cli.EXIT_CLOSED_PIPE


def test_db_info_piped_to_head_exits_quietly(hostile):
    command = f"{sys.executable} -m core.cli db info {hostile['db']} | head -2; exit ${{PIPESTATUS[0]}}"
    result = subprocess.run(["bash", "-c", command], capture_output=True, text=True, timeout=120, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    assert result.stderr == "", result.stderr
    assert len(result.stdout.splitlines()) == 2
    assert result.returncode in (0, cli.EXIT_CLOSED_PIPE)


def _strict_json(text: str):
    def refuse(constant):
        raise AssertionError(f"{constant} is not JSON")
    return json.loads(text, parse_constant=refuse)


def test_db_info_is_strict_json(tmp_path, capsys):
    database = random_database(n_subjects=3)
    database.provenance.update({"noise": float("nan"), "scale": float("inf"), "offset": np.float32("-inf")})
    database.save(tmp_path / "db")
    code, out, err = _run(["db", "info", tmp_path / "db"], capsys)
    assert code == 0, err
    summary = _strict_json(out)
    assert summary["provenance"]["noise"] is None and summary["provenance"]["scale"] is None
    assert summary["provenance"]["offset"] is None and summary["subjects"] == 3


def test_jsonfile_dumps_never_writes_nan(tmp_path):
    from core.jsonfile import dumps, read_json, write_json_atomic

    value = {"a": [1.0, float("nan"), np.float64("inf")], "b": np.arange(3), "c": Path("x"), 4: np.bool_(True)}
    assert _strict_json(dumps(value)) == {"a": [1.0, None, None], "b": [0, 1, 2], "c": "x", "4": True}
    path = write_json_atomic(tmp_path / "v.json", value)
    assert read_json(path, "test file")["a"] == [1.0, None, None]
    assert [p.name for p in tmp_path.iterdir()] == ["v.json"]


# -- error prefixes (issue 19) and help texts -----------------------------------------------------------------------


def _parsers(parser: argparse.ArgumentParser, name: str = ""):
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _parsers(sub, f"{name} {sub_name}".strip())


def test_synth_subjects_error_has_one_prefix(capsys):
    code, _, err = _run(["synth", "--subjects", "0", "--out", "x"], capsys)
    assert err.strip() == "omote: error: synth: argument --subjects: must be >= 1, got 0"
    assert code == 2


def test_every_subcommand_error_has_one_prefix(capsys):
    checked = 0
    for name, parser in _parsers(cli.build_parser()):
        with pytest.raises(cli.UsageError) as raised:
            parser.parse_args(["--zz-no-such-option"])
        message = str(raised.value)
        assert message.startswith(f"{name}: " if name else "unrecognized"), message
        assert "omote" not in message, message
        checked += 1
    assert checked >= 18
    for argv, prefix in ((["db"], "omote: error: db: a command is required"),
                         (["db", "model", "x", "--components", "0", "--out", "m.npz"], "omote: error: db model: "),
                         (["mesh", "info"], "omote: error: mesh info: ")):
        code, _, err = _run(argv, capsys)
        assert code == 2 and err.startswith(prefix) and err.count("omote: error:") == 1, err


def test_every_option_has_help_stating_its_default():
    problems = []
    for name, parser in _parsers(cli.build_parser()):
        formatter = parser._get_formatter()
        for action in parser._actions:
            if not action.option_strings or isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
                continue
            where = f"omote {name} {'/'.join(action.option_strings)}".replace("  ", " ")
            if not action.help:
                problems.append(f"{where}: no help text")
                continue
            default = action.default
            if default is None or default is False or default == argparse.SUPPRESS or default == []:
                continue
            shown = formatter._get_help_string(action) % {"default": default, "prog": parser.prog}
            values = default if isinstance(default, (list, tuple)) else [default]
            if "default" not in shown.lower() or not all(str(v) in shown for v in values):
                problems.append(f"{where}: help {shown!r} does not state the default {default!r}")
    assert not problems, "\n".join(problems)


def test_help_renders_for_every_parser():
    for name, parser in _parsers(cli.build_parser()):
        text = parser.format_help()
        assert "usage:" in text, name
