"""Hostile input, round two (issue 15, items 8 and 10, and evaluate's defaults): outputs are whole or absent.

* ``estimate`` into an existing folder replaces it as a whole (no stale posture stays); a failed or killed run leaves
  the old folder as it was; a folder that is not an estimate is refused before any work.
* ``fit`` with a bad ``--report`` and ``db export --format xyz`` fail before any work and leave nothing.
* staging folders left by killed ``synth`` runs are removed by the next run.
* ``isotropic_remesh`` predicts its result's size and refuses over the face limit before running.
* ``evaluate`` on a 12-subject database runs with its own defaults and says how it fitted them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from core import cli
from core.database import POSTURES
from core.io import write_mesh
from core.mesh import Mesh
from core.safefile import STAGING_MARK
from tests.core.helpers import grid_template, random_database

REPO = Path(__file__).resolve().parents[2]


def _main(argv, capsys) -> tuple[int, str, str]:
    capsys.readouterr()
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _staging(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if STAGING_MARK in p.name)


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("outputs")
    database = random_database(n_subjects=6)
    f = {"root": root, "db": database.save(root / "db")}
    f["neutral"] = write_mesh(root / "neutral.ply", Mesh(database.shape("S000", "neutral"), database.faces))
    f["a_file"] = root / "plain_file"
    f["a_file"].write_text("x")
    return f


def _estimate_argv(inputs, out: Path) -> list:
    return ["estimate", "--db", inputs["db"], "--neutral", inputs["neutral"], "--components", "3",
            "--neighbours", "2", "--weights", "uniform", "--out", out]


def _old_estimate(folder: Path) -> dict[str, bytes]:
    """An earlier estimate folder, with a posture the new run does not write and another neutral."""
    folder.mkdir(parents=True)
    (folder / "estimate.json").write_text(json.dumps({"neutral": "someone_else.ply", "postures": ["smile"]}))
    (folder / "smile.ply").write_text("stale")
    (folder / "i.ply").write_text("old i")
    return _tree(folder)


# -- estimate ---------------------------------------------------------------------------------------------------


def test_estimate_replaces_an_earlier_estimate_as_a_whole(inputs, tmp_path, capsys):
    out = tmp_path / "estimate"
    _old_estimate(out)
    code, stdout, err = _main(_estimate_argv(inputs, out), capsys)
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["estimate.json", "i.ply", "wide_open.ply"]
    summary = json.loads((out / "estimate.json").read_text())
    assert summary["neutral"] == str(inputs["neutral"]) and summary["postures"] == ["i", "wide_open"]
    assert _staging(tmp_path) == []


def test_failed_estimate_leaves_the_old_folder(inputs, tmp_path, capsys, monkeypatch):
    import core.io

    out = tmp_path / "estimate"
    before = _old_estimate(out)
    calls = []
    real = core.io.write_mesh

    def failing(path, mesh, *args, **kwargs):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device", str(path))
        return real(path, mesh, *args, **kwargs)

    monkeypatch.setattr(core.io, "write_mesh", failing)
    code, _, err = _main(_estimate_argv(inputs, out), capsys)
    assert code == 2 and err.startswith("omote: error: ") and "No space left" in err
    assert len(calls) == 2 and _tree(out) == before
    assert _staging(tmp_path) == []


def test_killed_estimate_leaves_the_old_folder_and_its_staging_goes_next_run(inputs, tmp_path, capsys):
    out = tmp_path / "estimate"
    before = _old_estimate(out)
    script = textwrap.dedent(f"""
        import os, signal, sys
        import core.io
        from core import cli
        real = core.io.write_mesh
        def killed(path, mesh, *args, **kwargs):
            real(path, mesh, *args, **kwargs)
            os.kill(os.getpid(), signal.SIGKILL)  # after the first posture, in the middle of the folder
        core.io.write_mesh = killed
        sys.exit(cli.main({[str(a) for a in _estimate_argv(inputs, out)]!r}))
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    assert result.returncode == -signal.SIGKILL, result.stderr
    assert _tree(out) == before
    assert len(_staging(tmp_path)) == 1, "the killed run's staging folder is there"
    code, _, err = _main(_estimate_argv(inputs, out), capsys)
    assert code == 0, err
    assert _staging(tmp_path) == [], "the next run removed the killed run's staging folder"
    assert "smile.ply" not in {p.name for p in out.iterdir()}


def test_estimate_refuses_a_folder_that_is_not_an_estimate_before_any_work(inputs, tmp_path, capsys, monkeypatch):
    import core.estimate

    def never(*args, **kwargs):
        raise AssertionError("the estimate ran although --out is refused")

    monkeypatch.setattr(core.estimate, "estimate_expressions", never)
    precious = tmp_path / "my_documents"
    precious.mkdir()
    (precious / "thesis.tex").write_text("years of work")
    for out, says in ((precious, "not an estimate folder"), (inputs["a_file"], "not a folder"),
                      (inputs["a_file"] / "x", "plain_file")):
        code, _, err = _main(_estimate_argv(inputs, out), capsys)
        assert code == 2 and says in err and len(err.strip().splitlines()) == 1, err
    assert (precious / "thesis.tex").read_text() == "years of work"


# -- fit, db export ---------------------------------------------------------------------------------------------


def test_fit_with_a_bad_report_path_fails_before_any_work(inputs, tmp_path, capsys, monkeypatch):
    import core.template

    def never(*args, **kwargs):
        raise AssertionError("the fit started although --report cannot be written")

    monkeypatch.setattr(core.template, "load_template", never)
    out = tmp_path / "fit.ply"
    folder = tmp_path / "a_folder"
    folder.mkdir()
    for report, says in ((inputs["a_file"] / "report.json", "plain_file"), (folder, "is a folder"),
                         (out, "same file")):
        code, _, err = _main(["fit", inputs["neutral"], "--annotations", inputs["a_file"], "--out", out,
                              "--report", report], capsys)
        assert code == 2 and says in err and len(err.strip().splitlines()) == 1, err
    code, _, err = _main(["fit", inputs["neutral"], "--annotations", inputs["a_file"], "--out",
                          tmp_path / "fit.xyz"], capsys)
    assert code == 2 and "xyz" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_folder"]


def test_fit_outputs_are_both_written_or_neither(tmp_path, monkeypatch):
    import core.io

    template = grid_template()
    mesh = Mesh(template.vertices, template.faces)
    args = argparse.Namespace(out=tmp_path / "fit.ply", report=tmp_path / "report.json")
    cli._write_fit_outputs(args, mesh, {"error": float("nan")})
    assert json.loads((tmp_path / "report.json").read_text()) == {"error": None}
    assert (tmp_path / "fit.ply").is_file()

    def failing(path, *args, **kwargs):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(core.io, "write_mesh", failing)
    args = argparse.Namespace(out=tmp_path / "second.ply", report=tmp_path / "second.json")
    with pytest.raises(OSError):
        cli._write_fit_outputs(args, mesh, {"error": 1.0})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit.ply", "report.json"]


def test_db_export_with_a_bad_format_leaves_nothing(inputs, tmp_path, capsys):
    out = tmp_path / "export"
    code, _, err = _main(["db", "export", inputs["db"], "--out", out, "--format", "xyz"], capsys)
    assert code == 2 and "xyz" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    code, _, err = _main(["db", "export", inputs["db"], "--out", out, "--format", "OBJ"], capsys)
    assert code == 0, err
    assert (out / "manifest.csv").is_file() and (out / "S000_neutral.obj").is_file()


# -- synth: staging of killed runs ------------------------------------------------------------------------------


def test_synth_removes_the_staging_of_killed_runs(tmp_path, capsys):
    out = tmp_path / "db"
    script = textwrap.dedent(f"""
        import os, signal
        from core.safefile import atomic_folder
        with atomic_folder({str(out)!r}) as staging:
            (staging / "shapes.npy").write_bytes(b"x" * 100_000)
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120, cwd=REPO,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    assert result.returncode == -signal.SIGKILL, result.stderr
    assert len(_staging(tmp_path)) == 1 and not out.exists()
    code, _, err = _main(["synth", "--subjects", "2", "--out", out], capsys)
    assert code == 0, err
    assert _staging(tmp_path) == []
    assert (out / "database.json").is_file()


def test_synth_refuses_a_folder_that_is_not_a_database_before_any_work(tmp_path, capsys, monkeypatch):
    from core.synth import generate

    monkeypatch.setattr(generate, "generate_database_job", lambda *a, **k: (_ for _ in ()).throw(AssertionError()))
    (tmp_path / "notes.txt").write_text("keep")
    code, _, err = _main(["synth", "--subjects", "2", "--out", tmp_path], capsys)
    assert code == 2 and "not an Omote database" in err
    assert (tmp_path / "notes.txt").read_text() == "keep"


# -- isotropic_remesh -------------------------------------------------------------------------------------------


def _face_sized_surface() -> Mesh:
    """A 200 x 250 mm grid (50,000 mm^2, a whole head's front)."""
    template = grid_template(nx=21, ny=26, spacing=10.0)
    return Mesh(template.vertices, template.faces)


def test_isotropic_remesh_refuses_a_tiny_target_before_running():
    from core.cleanup import IsotropicRemesh
    from core.errors import MeshError

    mesh = _face_sized_surface()
    started = time.process_time()
    with pytest.raises(MeshError, match=r"about 1,154,700,5\d\d triangles.*at least 0\.07\d* mm"):
        IsotropicRemesh(target_edge_mm=0.01).apply(mesh)
    assert time.process_time() - started < 2.0, "the refusal came after work"


def test_isotropic_remesh_prediction_is_close_to_the_result():
    from core.cleanup import IsotropicRemesh

    mesh = _face_sized_surface()
    for length in (4.0, 8.0):
        step = IsotropicRemesh(target_edge_mm=length)
        predicted, actual = step.predicted_faces(mesh.area()), step.apply(mesh).n_faces
        assert 0.4 * predicted <= actual <= 1.2 * predicted, (length, predicted, actual)


def test_clean_refuses_a_remesh_over_the_limit_in_one_line(tmp_path, capsys):
    from core.cleanup import IsotropicRemesh, Pipeline

    scan = write_mesh(tmp_path / "scan.ply", _face_sized_surface())
    pipeline = Pipeline((IsotropicRemesh(target_edge_mm=0.01),)).save(tmp_path / "pipeline.json")
    code, _, err = _main(["clean", scan, "--unit", "mm", "--pipeline", pipeline, "--out", tmp_path / "out.ply"],
                         capsys)
    assert code == 2 and "omote: error: " in err and "isotropic_remesh" in err and "at least" in err
    assert "Traceback" not in err and not (tmp_path / "out.ply").exists()


# -- evaluate on a small database -------------------------------------------------------------------------------


def test_evaluate_defaults_fit_a_12_subject_database(tmp_path, capsys):
    database = random_database(n_subjects=12, postures=tuple(POSTURES)).save(tmp_path / "db")
    code, stdout, err = _main(["evaluate", database, "--methods", "paper", "uniform-knn", "--out", tmp_path / "r"],
                              capsys)
    assert code == 0, err
    notes = [line for line in err.splitlines() if line.startswith("omote: note:")]
    assert len(notes) == 1 and "neighbours sweep 1,2,3,5,8" in notes[0] and "11 neighbours" in notes[0], err
    report = json.loads((tmp_path / "r" / "report.json").read_text())
    assert sorted(map(int, report["sweeps"]["neighbours"])) == [1, 2, 3, 5, 8]
    code, _, err = _main(["evaluate", database, "--neighbours-sweep", "20", "--out", tmp_path / "r2"], capsys)
    assert code == 2 and "20" in err, "a sweep given by the user is not cut silently"


def test_evaluation_defaults_keep_what_the_user_gives():
    from core.evaluate import DEFAULT_NEIGHBOUR_SWEEP, evaluation_defaults

    large = random_database(n_subjects=25, postures=("neutral", "i", "o"))
    assert evaluation_defaults(large) == (50, DEFAULT_NEIGHBOUR_SWEEP, [])
    small = random_database(n_subjects=4, postures=("neutral", "i"))
    components, sweep, notes = evaluation_defaults(small)
    assert sweep == (1, 2, 3) and components == 5 and len(notes) == 2
    assert evaluation_defaults(small, 3, (1, 20)) == (3, (1, 20), [])
    assert np.isfinite(components)


def test_synth_scan_checks_both_outputs_before_any_work(inputs, tmp_path, capsys, monkeypatch):
    import core.synth.scan

    def never(*args, **kwargs):
        raise AssertionError("the scan was simulated although an output cannot be written")

    monkeypatch.setattr(core.synth.scan, "synthesize_scan", never)
    source = ["synth-scan", "--db", inputs["db"], "--subject", "S000"]
    for outputs, says in (([tmp_path / "scan.ply", inputs["a_file"] / "truth.json"], "plain_file"),
                          ([tmp_path / "scan.xyz", tmp_path / "truth.json"], "xyz"),
                          ([tmp_path / "missing" / "scan.ply", tmp_path / "truth.json"], "does not exist"),
                          ([tmp_path / "scan.ply", tmp_path / "scan.ply"], "same file")):
        code, _, err = _main(source + ["--out", outputs[0], "--truth", outputs[1]], capsys)
        assert code == 2 and says in err and len(err.strip().splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == []


KILLS = 6


def test_estimate_killed_at_random_moments_leaves_old_or_new(inputs, tmp_path, capsys):
    """SIGKILL `omote estimate` at random moments of its run (over an earlier estimate): after each kill the folder
    is the earlier estimate or a complete new one, never a mix; the next run leaves no staging behind."""
    import random

    out = tmp_path / "estimate"
    argv = [sys.executable, "-m", "core.cli", *map(str, _estimate_argv(inputs, out))]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    started = time.perf_counter()
    assert subprocess.run(argv, capture_output=True, timeout=300, cwd=REPO, env=env).returncode == 0
    duration = time.perf_counter() - started
    new = _tree(out)
    assert sorted(new) == ["estimate.json", "i.ply", "wide_open.ply"]
    rng = random.Random(15)
    outcomes = []
    for _ in range(KILLS):
        shutil.rmtree(out)
        old = _old_estimate(out)
        child = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO, env=env)
        time.sleep(rng.uniform(0.5, 1.1) * duration)
        child.kill()
        child.wait(timeout=60)
        found = _tree(out)
        assert found in (old, new), f"a mix of the old and new estimate: {sorted(found)}"
        outcomes.append("old" if found == old else "new")
    assert _main(_estimate_argv(inputs, out), capsys)[0] == 0
    assert _staging(tmp_path) == [] and _tree(out) == new
    print(f"{KILLS} kills over a {duration:.2f} s run: {outcomes}")
