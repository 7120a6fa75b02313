"""CLI audit: every bad file or argument, for every subcommand, gives exit code 2 and one line
``omote: error: ...`` on stderr naming what is wrong and where, never a traceback.

Most cases run through ``core.cli.main`` in-process (fast); a few run ``python -m gui.launch`` in a subprocess to
check the real entry point. ``test_every_subcommand_is_audited`` fails when a subcommand is added without cases.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from core import cli
from core.io import write_mesh
from core.mesh import Mesh
from tests.core.helpers import grid_template, random_database

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """Good and bad inputs, made once: name -> path."""
    root = tmp_path_factory.mktemp("cli_errors")
    f = {"root": root}
    rng = np.random.default_rng(0)
    f["missing"] = root / "no_such_file.ply"
    f["empty"] = root / "empty.ply"
    f["empty"].write_bytes(b"")
    f["corrupt_ply"] = root / "corrupt.ply"
    f["corrupt_ply"].write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999\n"
                                 b"property float x\nend_header\n" + rng.bytes(64))
    f["garbage_ply"] = root / "garbage.ply"
    f["garbage_ply"].write_bytes(rng.bytes(300))
    f["unknown_suffix"] = root / "scan.xyz"
    f["unknown_suffix"].write_text("1 2 3\n")
    f["a_folder"] = root / "folder.ply"
    f["a_folder"].mkdir()
    template = grid_template()
    f["grid_mesh"] = write_mesh(root / "grid.ply", Mesh(template.vertices, template.faces))
    f["db"] = random_database(n_subjects=4).save(root / "db")
    f["no_db"] = root / "not_a_db"
    f["no_db"].mkdir()
    f["bad_db_json"] = root / "bad_db_json"
    random_database(n_subjects=3).save(f["bad_db_json"])
    (f["bad_db_json"] / "database.json").write_bytes(b"\xff\xfe{not json")
    f["bad_db_shapes"] = root / "bad_db_shapes"
    random_database(n_subjects=3).save(f["bad_db_shapes"])
    (f["bad_db_shapes"] / "shapes.npy").write_bytes(b"\x93NUMPY garbage")
    f["bad_json"] = root / "bad.json"
    f["bad_json"].write_bytes(b"{\"landmarks\": [1, 2,")
    f["latin1_json"] = root / "latin1.json"
    f["latin1_json"].write_bytes("{\"landmarks\": {\"é\": [1, 2, 3]}}".encode("latin-1"))
    f["wrong_json"] = root / "wrong.json"
    f["wrong_json"].write_text(json.dumps([1, 2, 3]))
    f["few_landmarks"] = root / "few.json"
    f["few_landmarks"].write_text(json.dumps({"landmarks": {"nose_tip": [0, 0, 0]}}))
    f["nan_landmarks"] = root / "nan.json"
    f["nan_landmarks"].write_text('{"landmarks": {"nose_tip": [NaN, 0, Infinity]}}')
    f["bad_pipeline"] = root / "pipeline.json"
    f["bad_pipeline"].write_text(json.dumps({"steps": [{"kind": "no_such_step"}]}))
    f["manifest_no_columns"] = root / "no_columns.csv"
    f["manifest_no_columns"].write_text("a,b\n1,2\n")
    f["manifest_missing_mesh"] = root / "missing_mesh.csv"
    f["manifest_missing_mesh"].write_text("subject,posture,file\nS1,neutral,nothing_here.ply\n")
    f["manifest_bad_mesh"] = root / "bad_mesh.csv"
    f["manifest_bad_mesh"].write_text("subject,posture,file\nS1,neutral,garbage.ply\nS2,neutral,grid.ply\n")
    f["manifest_binary"] = root / "binary.csv"
    f["manifest_binary"].write_bytes(rng.bytes(200))
    f["a_file"] = root / "plain_file"
    f["a_file"].write_text("x")
    return f


def _cases(f: dict[str, Path]) -> dict[str, list[tuple[list[str], str | None]]]:
    """subcommand -> [(argv, a substring the error line must hold (the bad file's name or the option))]."""
    p = {k: str(v) for k, v in f.items()}
    out = str(f["root"] / "out")
    return {
        "": [(["--no-such-flag"], "--no-such-flag"), (["no-such-command"], "no-such-command")],
        "demo": [(["demo", "--size"], "--size")],
        "synth": [(["synth", "--subjects", "0", "--out", out], "--subjects"),
                  (["synth", "--subjects", "two", "--out", out], "two"),
                  (["synth", "--style-correlation", "3", "--out", out], "--style-correlation"),
                  (["synth"], "--out")],
        "template": [(["template"], "command"),
                     (["template", "info", p["missing"]], "no_such_file"),
                     (["template", "info", p["no_db"]], "not_a_db"),
                     (["template", "export", "no-such-template", "--out", out], "no-such-template"),
                     (["template", "export", "default", "--out", p["a_file"]], "plain_file")],
        "import-ict": [(["import-ict", p["missing"], "--out", out], "no_such_file"),
                       (["import-ict", p["no_db"], "--out", out], "not_a_db"),
                       (["import-ict", p["no_db"], "--subjects", "-3", "--out", out], "--subjects")],
        "synth-scan": [(["synth-scan", "--db", p["missing"], "--subject", "S000", "--out", out + ".ply",
                         "--truth", out + ".json"], "no_such_file"),
                       (["synth-scan", "--db", p["db"], "--out", out + ".ply", "--truth", out + ".json"],
                        "--subject"),
                       (["synth-scan", "--db", p["db"], "--subject", "NOBODY", "--out", out + ".ply",
                         "--truth", out + ".json"], "NOBODY"),
                       (["synth-scan", "--mesh", p["garbage_ply"], "--out", out + ".ply",
                         "--truth", out + ".json"], "garbage.ply"),
                       (["synth-scan", "--mesh", p["grid_mesh"], "--out", out + ".ply",
                         "--truth", out + ".json"], "grid.ply"),
                       (["synth-scan", "--db", p["db"], "--mesh", p["grid_mesh"], "--out", out + ".ply",
                         "--truth", out + ".json"], "--mesh")],
        "mesh": [(["mesh"], "command"),
                 (["mesh", "info", p["missing"]], "no_such_file"),
                 (["mesh", "info", p["empty"]], "empty.ply"),
                 (["mesh", "info", p["corrupt_ply"]], "corrupt.ply"),
                 (["mesh", "info", p["garbage_ply"]], "garbage.ply"),
                 (["mesh", "info", p["unknown_suffix"]], "scan.xyz"),
                 (["mesh", "info", p["a_folder"]], "folder.ply")],
        "batch": [(["batch", p["missing"], "--out", out], "no_such_file"),
                  (["batch", p["manifest_no_columns"], "--out", out], "no_columns.csv"),
                  (["batch", p["manifest_binary"], "--out", out], "binary.csv"),
                  (["batch", p["manifest_missing_mesh"], "--out", out, "--steps", "clean,paint"], "paint"),
                  (["batch", p["manifest_missing_mesh"], "--out", out, "--workers", "0"], "--workers"),
                  (["batch", p["manifest_missing_mesh"], "--out", out, "--scheduler", "somewhere"], "somewhere"),
                  (["batch", p["manifest_missing_mesh"], "--out", out, "--workers", "2", "--scheduler",
                    "tcp://127.0.0.1:1"], "--scheduler"),
                  (["batch", p["manifest_missing_mesh"], "--out", p["a_file"]], "plain_file"),
                  (["batch", p["manifest_missing_mesh"], "--out", out, "--pipeline", p["bad_json"]], "bad.json"),
                  (["batch", p["manifest_missing_mesh"], "--out", out, "--model", p["missing"]], "no_such_file"),
                  (["batch", p["manifest_missing_mesh"]], "--out")],
        "clean": [(["clean", p["missing"], "--out", out + ".ply"], "no_such_file"),
                  (["clean", p["garbage_ply"], "--out", out + ".ply"], "garbage.ply"),
                  (["clean", p["grid_mesh"], "--pipeline", p["missing"], "--out", out + ".ply"], "no_such_file"),
                  (["clean", p["grid_mesh"], "--pipeline", p["bad_json"], "--out", out + ".ply"], "bad.json"),
                  (["clean", p["grid_mesh"], "--pipeline", p["bad_pipeline"], "--out", out + ".ply"],
                   "pipeline.json"),
                  (["clean", p["grid_mesh"]], "--out"),
                  (["clean", p["grid_mesh"], "--unit", "km", "--out", out + ".ply"], "km"),
                  (["clean", p["grid_mesh"], "--write-default-pipeline", str(f["a_file"] / "p.json")],
                   "plain_file")],
        "annotate": [(["annotate", p["missing"], "--landmarks", p["few_landmarks"], "--out", out + ".json"],
                      "no_such_file"),
                     (["annotate", p["grid_mesh"], "--landmarks", p["missing"], "--out", out + ".json"],
                      "no_such_file"),
                     (["annotate", p["grid_mesh"], "--landmarks", p["bad_json"], "--out", out + ".json"],
                      "bad.json"),
                     (["annotate", p["grid_mesh"], "--landmarks", p["latin1_json"], "--out", out + ".json"],
                      "latin1.json"),
                     (["annotate", p["grid_mesh"], "--landmarks", p["wrong_json"], "--out", out + ".json"],
                      "wrong.json"),
                     (["annotate", p["grid_mesh"], "--landmarks", p["few_landmarks"], "--no-detect", "--out",
                       out + ".json"], "few.json"),
                     (["annotate", p["grid_mesh"], "--landmarks", p["few_landmarks"], "--out", out + ".json"],
                      "by hand"),
                     (["annotate", p["grid_mesh"], "--no-detect", "--out", out + ".json"], "--landmarks"),
                     (["annotate", p["grid_mesh"], "--landmarks", p["nan_landmarks"], "--out", out + ".json"],
                      "nan.json")],
        "photo": [(["photo", p["missing"], "--out", out, "--db", p["db"]], "no_such_file"),
                  (["photo", p["garbage_ply"], "--out", out, "--db", p["db"]], "garbage.ply"),
                  (["photo", p["missing"], "--out", out, "--components", "0"], "--components"),
                  (["photo", p["missing"], "--out", str(f["a_file"])], "not a folder")],
        "landmarks": [(["landmarks", p["missing"], "--out", out + ".json"], "no_such_file"),
                      (["landmarks", p["grid_mesh"], "--out", out + ".json"], "by hand"),
                      (["landmarks", p["grid_mesh"], "--out", out + ".json", "--views", str(f["a_file"])],
                       "not a folder")],
        "fit": [(["fit", p["missing"], "--annotations", p["few_landmarks"], "--out", out + ".ply"], "no_such_file"),
                (["fit", p["grid_mesh"], "--annotations", p["missing"], "--out", out + ".ply"], "no_such_file"),
                (["fit", p["grid_mesh"], "--annotations", p["bad_json"], "--out", out + ".ply"], "bad.json"),
                (["fit", p["grid_mesh"], "--annotations", p["wrong_json"], "--out", out + ".ply"], "wrong.json"),
                (["fit", p["grid_mesh"], "--annotations", p["nan_landmarks"], "--out", out + ".ply"], None),
                (["fit", p["grid_mesh"], "--annotations", p["few_landmarks"], "--template", p["missing"],
                  "--out", out + ".ply"], "no_such_file"),
                (["fit", p["grid_mesh"], "--annotations", p["few_landmarks"], "--frame", "world",
                  "--out", out + ".ply"], "world")],
        "db": [(["db"], "command"),
               (["db", "info", p["missing"]], "no_such_file"),
               (["db", "info", p["no_db"]], "not_a_db"),
               (["db", "info", p["bad_db_json"]], "bad_db_json"),
               (["db", "info", p["bad_db_shapes"]], "bad_db_shapes"),
               (["db", "info", p["a_file"]], "plain_file"),
               (["db", "export", p["bad_db_json"], "--out", out], "bad_db_json"),
               (["db", "export", p["db"], "--out", out, "--format", "xyz"], "xyz"),
               (["db", "export", p["db"], "--out", p["a_file"]], "plain_file"),
               (["db", "model", p["db"], "--components", "0", "--out", out + ".npz"], "--components"),
               (["db", "model", p["db"], "--components", "-0.5", "--out", out + ".npz"], "--components"),
               (["db", "model", p["db"], "--posture", "no_such_posture", "--out", out + ".npz"], "no_such_posture"),
               (["db", "model", p["db"], "--components", "2", "--out", str(f["a_file"] / "m.npz")], "plain_file"),
               (["db", "import", p["missing"], "--out", out], "no_such_file"),
               (["db", "import", p["empty"], "--out", out], "empty.ply"),
               (["db", "import", p["manifest_binary"], "--out", out], "binary.csv"),
               (["db", "import", p["manifest_no_columns"], "--out", out], "no_columns.csv"),
               (["db", "import", p["manifest_missing_mesh"], "--out", out], "nothing_here.ply"),
               (["db", "import", p["manifest_bad_mesh"], "--out", out], "garbage.ply"),
               (["db", "import", p["manifest_no_columns"], "--align", "affine", "--out", out], "affine")],
        "estimate": [(["estimate", "--db", p["missing"], "--neutral", p["grid_mesh"], "--out", out], "no_such_file"),
                     (["estimate", "--db", p["db"], "--neutral", p["missing"], "--out", out], "no_such_file"),
                     (["estimate", "--db", p["db"], "--neutral", p["garbage_ply"], "--out", out], "garbage.ply"),
                     (["estimate", "--db", p["db"], "--neutral", p["corrupt_ply"], "--out", out], "corrupt.ply"),
                     (["estimate", "--db", p["db"], "--neutral", p["grid_mesh"], "--neighbours", "0", "--out", out],
                      "--neighbours"),
                     (["estimate", "--db", p["db"], "--neutral", p["grid_mesh"], "--weights", "a,b", "--out", out],
                      "a,b"),
                     (["estimate", "--db", p["db"], "--neutral", p["grid_mesh"], "--weights", "nan,nan",
                       "--out", out], None),
                     (["estimate", "--db", p["db"], "--neutral", p["grid_mesh"], "--exclude", "S000",
                       "--exclude", "S001", "--exclude", "S002", "--exclude", "S003", "--out", out], None),
                     (["estimate", "--db", p["db"], "--neutral", p["grid_mesh"], "--components", "2", "--neighbours", "2",
                       "--out", str(f["a_file"] / "x")],
                      "plain_file")],
        "evaluate": [(["evaluate", p["missing"], "--out", out], "no_such_file"),
                     (["evaluate", p["bad_db_json"], "--out", out], "bad_db_json"),
                     (["evaluate", p["db"], "--methods", "no_such_method", "--out", out], "no_such_method"),
                     (["evaluate", p["db"], "--components-sweep", "1,x", "--out", out], "1,x"),
                     (["evaluate", p["db"], "--subjects", "NOBODY", "--out", out], "NOBODY")],
    }


def _subcommands() -> list[str]:
    parser = cli.build_parser()
    action = next(a for a in parser._actions if a.dest == "command")
    return sorted(action.choices)


def test_every_subcommand_is_audited(files):
    assert set(_subcommands()) <= set(_cases(files)), "add error cases for the new subcommand(s) here"


def _check_one_line(code: int, err: str, expected: str | None, argv: list[str]) -> None:
    assert code == 2, f"{argv}: exit code {code}, stderr {err!r}"
    assert "Traceback" not in err, f"{argv}: traceback\n{err}"
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"{argv}: {len(lines)} lines on stderr:\n{err}"
    assert lines[0].startswith("omote: error: "), f"{argv}: {lines[0]!r}"
    if expected is not None:
        assert expected in lines[0], f"{argv}: the error does not say where ({expected!r}): {lines[0]!r}"


@pytest.mark.parametrize("command", sorted(["", "demo", "synth", "template", "import-ict", "synth-scan", "mesh",
                                            "batch", "clean", "landmarks", "annotate", "fit", "db", "estimate",
                                            "evaluate", "photo"]))
def test_bad_input_is_one_line_exit_2(command, files, capsys):
    failures = []
    for argv, expected in _cases(files)[command]:
        capsys.readouterr()
        try:
            code = cli.main(argv)
            _check_one_line(code, capsys.readouterr().err, expected, argv)
        except AssertionError as error:
            failures.append(str(error))
        except BaseException as error:  # noqa: BLE001 - anything escaping main is what this test looks for
            failures.append(f"{argv}: {type(error).__name__} escaped cli.main: {error}")
    assert not failures, "\n\n".join(failures)


@pytest.mark.parametrize("name, argv, expected", [
    ("bad flag", ["--no-such-flag"], "--no-such-flag"),
    ("corrupt mesh", ["mesh", "info", "{corrupt_ply}"], "corrupt.ply"),
    ("missing database", ["db", "info", "{missing}"], "no_such_file"),
    ("bad annotation", ["fit", "{grid_mesh}", "--annotations", "{bad_json}", "--out", "{root}/o.ply"], "bad.json"),
])
def test_entry_point_subprocess(name, argv, expected, files):
    argv = [a.format(**{k: str(v) for k, v in files.items()}) for a in argv]
    result = subprocess.run([sys.executable, "-m", "gui.launch", *argv], cwd=REPO, capture_output=True, text=True,
                            timeout=120, env={**os.environ, "QT_QPA_PLATFORM": "offscreen"})
    _check_one_line(result.returncode, result.stderr, expected, argv)
