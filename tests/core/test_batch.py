"""omote batch (core.batch): a Dask LocalCluster of 2 workers on 4 small simulated scans, one corrupt; a killed
worker, a killed driver; the zero-click annotation in a batch.

The scans are simulated raw scans of 12,000 range samples; the steps are clean and fit, with the landmarks of each
scan's truth file (the manifest's landmarks column), except in the one test of the zero-click annotation in a batch
(one scan; the detection itself is tested in test_landmarks.py and test_annotation.py).
"""

from __future__ import annotations

import contextlib
import csv
import importlib.util
import io
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from core import cli
from core.batch import (
    THUMBNAIL_SIZE,
    BatchError,
    local_cluster,
    progress_line,
    read_batch_manifest,
    read_status,
    run_batch,
)
from core.synth.scan import ScanOptions, write_scan_manifest

STEPS = ("clean", "fit")


@pytest.fixture(scope="module")
def manifest(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("batch_scans")
    path = write_scan_manifest(folder, 4, seed=0, options=ScanOptions(target_vertices=12_000))
    (folder / "scan_3.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\nnot numbers\n")
    return path


@pytest.fixture(scope="module")
def batch(manifest, tmp_path_factory) -> tuple[Path, list[str], str]:
    """`omote batch` run once (2 local workers): its folder, the progress lines on stderr and stdout."""
    out = tmp_path_factory.mktemp("batch") / "out"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = cli.main(["batch", str(manifest), "--out", str(out), "--steps", "fit,clean", "--workers", "2"])
    assert code == 0, stderr.getvalue()
    return out, stderr.getvalue().splitlines(), stdout.getvalue()


def test_the_corrupt_scan_fails_alone_and_the_others_are_done(batch):
    out, lines, stdout = batch
    assert stdout.count("\n") == 1 and "3 done, 0 skipped, 1 failed" in stdout
    rows = {row["subject"]: row for row in read_status(out)}
    assert sorted(rows) == ["s0", "s1", "s2", "s3"]
    assert rows["s3"]["state"] == "failed" and "scan_3.ply" in rows["s3"]["error"]
    assert "\n" not in rows["s3"]["error"]
    assert not (out / "items" / "s3" / "neutral").exists()  # an item's folder is whole or absent
    for subject in ("s0", "s1", "s2"):
        row = rows[subject]
        assert row["state"] == "done" and row["error"] is None
        assert row["verdict"] in ("pass", "check")
        assert 0 < row["distance_mean_mm"] < 1.0
        assert row["flipped_triangles"] >= 0 and row["seconds"] > 0 and 0 < row["cpu_seconds"]
        assert row["runs"] == 1 and row["started"] < row["finished"]
        assert len(row["input_sha256"]) == 64 and len(row["parameters_sha256"]) == 64
        folder = out / "items" / subject / "neutral"
        assert sorted(p.name for p in folder.iterdir()) == ["cleaned.ply", "fit.ply", "log.txt", "report.json",
                                                             "thumbnail.png"]
    counts = [line for line in lines if line.startswith(("1/4", "2/4", "3/4", "4/4"))]
    first = [line for line in lines if line.startswith("4 items: 4 to run, 0 done before; 2 workers")]
    assert len(first) == 1, lines
    assert ("; dashboard http" in first[0]) == (importlib.util.find_spec("bokeh") is not None)  # a dashboard needs it
    assert len(counts) == 4 and counts[-1].startswith("4/4 items [####################]"), lines
    assert "1 failed; 0 s left" in counts[-1], lines
    assert [line for line in counts if "s3/neutral: failed (" in line and "scan_3.ply" in line], lines


def test_the_progress_line_counts_and_estimates_the_time_left():
    line = progress_line(8, 1, 2, 1, [10.0, 20.0], 2, "s1/neutral", {"state": "done", "verdict": "pass"})
    assert line == "4/8 items [##########..........] (1 done, 2 skipped, 1 failed; 30 s left) s1/neutral: pass"
    failed = progress_line(8, 1, 2, 2, [10.0], 2, "s2/neutral", {"state": "failed", "error": "bad: " + "x" * 200})
    assert failed.endswith("s2/neutral: failed (bad: " + "x" * 112 + "...)") and "; 15 s left)" in failed


def test_summaries_list_every_item(batch):
    out = batch[0]
    with open(out / "summary.csv", newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert [r["subject"] for r in rows] == ["s0", "s1", "s2", "s3"]
    assert [r["state"] for r in rows] == ["done", "done", "done", "failed"]
    text = (out / "summary.md").read_text()
    assert "4 items: 3 done, 1 failed" in text and text.count("\n| s") == 5  # the header and 4 items


def test_each_done_item_has_a_heat_map_thumbnail(batch):
    """A PNG of THUMBNAIL_SIZE pixels, linked from summary.md and summary.csv: the face in heat-map colours (inferno,
    saturated) on the white background, not a blank or grey image."""
    import numpy as np
    from matplotlib import colormaps
    from PIL import Image

    out = batch[0]
    with open(out / "summary.csv", newline="") as stream:
        listed = {r["subject"]: r["thumbnail"] for r in csv.DictReader(stream)}
    assert listed["s3"] == "" and listed["s0"] == "items/s0/neutral/thumbnail.png"
    text = (out / "summary.md").read_text()
    inferno = (colormaps["inferno"](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.float64)
    for subject in ("s0", "s1", "s2"):
        assert f"![{subject}/neutral]({listed[subject]})" in text
        with Image.open(out / listed[subject]) as image:
            assert image.format == "PNG" and image.size == (THUMBNAIL_SIZE, THUMBNAIL_SIZE)
            pixels = np.asarray(image.convert("RGB"), dtype=np.float64).reshape(-1, 3)
        background = (pixels > 250).all(axis=1)
        assert 0.2 < 1 - background.mean() < 0.95  # the face fills much of the view, not all of it
        saturated = pixels.max(axis=1) - pixels.min(axis=1) > 30
        nearest = np.min(np.linalg.norm(pixels[saturated][:, None, :] - inferno[None, ::8], axis=2), axis=1)
        heat = saturated.copy()
        heat[saturated] = nearest < 40
        assert heat.mean() > 0.05, heat.mean()


def test_a_second_run_skips_the_done_items_and_retries_the_failed(batch, manifest):
    out = batch[0]
    before = {row["subject"]: row["finished"] for row in read_status(out)}
    fit_time = (out / "items" / "s0" / "neutral" / "fit.ply").stat().st_mtime_ns
    summary = run_batch(manifest, out, STEPS, workers=1)
    assert (summary.done, summary.skipped, summary.failed) == (0, 3, 1)
    after = {row["subject"]: row["finished"] for row in read_status(out)}
    assert {s: after[s] for s in ("s0", "s1", "s2")} == {s: before[s] for s in ("s0", "s1", "s2")}
    assert after["s3"] > before["s3"]  # the failed item is tried again
    assert (out / "items" / "s0" / "neutral" / "fit.ply").stat().st_mtime_ns == fit_time


def test_fits_csv_imports_with_db_import(batch, capsys):
    out = batch[0]
    database = out.parent / "db"
    assert cli.main(["db", "import", str(out / "fits.csv"), "--out", str(database)]) == 0
    assert "3 shapes of 3 subjects" in capsys.readouterr().out


def test_changed_parameters_redo_the_items(manifest, tmp_path):
    items = read_batch_manifest(manifest)
    assert [item.subject for item in items] == ["s0", "s1", "s2", "s3"]
    with pytest.raises(BatchError, match="paint"):
        run_batch(manifest, tmp_path / "out", ("clean", "paint"))
    assert not (tmp_path / "out").exists()


def test_a_worker_killed_mid_batch_loses_nothing(manifest, tmp_path):
    """An existing cluster (--scheduler): the worker process is killed while it fits; Dask runs its item again
    on the worker the nanny starts in its place."""
    from distributed import Client

    rows = manifest.read_text().splitlines()[:2]  # one good scan
    small = manifest.parent / "two.csv"
    small.write_text("\n".join(rows) + "\n")
    with local_cluster(1) as cluster, \
            Client(cluster) as client:
        pids = client.run(os.getpid)
        result = {}
        thread = threading.Thread(target=lambda: result.update(
            summary=run_batch(small, tmp_path / "out", STEPS, scheduler=cluster.scheduler_address)))
        thread.start()
        killed = None
        deadline = time.monotonic() + 30
        while killed is None and time.monotonic() < deadline:
            busy = [address for address, tasks in client.processing().items() if tasks]
            if busy:
                time.sleep(1.0)  # the item is under way
                killed = pids[busy[0]]
                os.kill(killed, signal.SIGKILL)
            time.sleep(0.05)
        thread.join(120)
    assert killed is not None and not thread.is_alive()
    summary = result["summary"]
    assert (summary.done, summary.failed) == (1, 0)
    assert all(row["state"] == "done" for row in read_status(tmp_path / "out"))


def _still_running(processes) -> list:
    import psutil

    running = []
    for process in processes:
        try:
            if process.is_running() and process.status() != psutil.STATUS_ZOMBIE:
                running.append(process)
        except psutil.NoSuchProcess:
            pass
    return running


def test_a_killed_driver_leaves_no_process_and_a_second_run_completes_the_rest_once(manifest, tmp_path):
    """`omote batch` (a subprocess, 2 local workers, 3 good scans) is SIGKILLed once an item is done and another is
    under way (its staging folder exists): its workers and their item processes end with it. A second run skips the
    done items (their start, finish and run count unchanged, their fit not rewritten), runs each other item once,
    and leaves no staging folder in items/."""
    import subprocess
    import sys

    import psutil

    from core.child_process import child_environment
    from core.safefile import STAGING_MARK

    small = manifest.parent / "three.csv"
    small.write_text("\n".join(manifest.read_text().splitlines()[:4]) + "\n")  # s0, s1, s2
    out = tmp_path / "out"
    driver = subprocess.Popen([sys.executable, "-m", "core.cli", "batch", str(small), "--out", str(out),
                               "--steps", ",".join(STEPS), "--workers", "2"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=child_environment())
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(driver.stderr), daemon=True)
    reader.start()

    def in_flight() -> list[Path]:
        return [p for p in (out / "items").glob("*/*") if STAGING_MARK in p.name] if (out / "items").is_dir() else []

    deadline = time.monotonic() + 180
    while not (any(line.startswith("1/3 items") for line in lines) and in_flight()):
        assert driver.poll() is None and time.monotonic() < deadline, lines
        time.sleep(0.05)
    descendants = psutil.Process(driver.pid).children(recursive=True)
    assert len(descendants) >= 4, descendants  # 2 workers (and whatever they started), 2 item processes
    driver.kill()
    driver.wait(10)
    deadline = time.monotonic() + 20
    while _still_running(descendants) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _still_running(descendants), [(p.pid, p.cmdline()) for p in _still_running(descendants)]
    before = {row["subject"]: row for row in read_status(out)}
    assert before and all(row["state"] == "done" and row["runs"] == 1 for row in before.values()), before
    assert len(before) < 3
    fit_times = {s: (out / "items" / s / "neutral" / "fit.ply").stat().st_mtime_ns for s in before}

    restarted = time.time()
    summary = run_batch(small, out, STEPS, workers=2)
    assert (summary.done, summary.skipped, summary.failed) == (3 - len(before), len(before), 0)
    after = {row["subject"]: row for row in read_status(out)}
    assert sorted(after) == ["s0", "s1", "s2"]
    for subject, row in after.items():
        assert row["state"] == "done" and row["runs"] == 1, row
        if subject in before:  # not run again
            assert (row["started"], row["finished"]) == (before[subject]["started"], before[subject]["finished"])
            assert row["finished"] < restarted
            assert (out / "items" / subject / "neutral" / "fit.ply").stat().st_mtime_ns == fit_times[subject]
        else:
            assert row["started"] > restarted
        assert sorted(p.name for p in (out / "items" / subject / "neutral").iterdir()) == [
            "cleaned.ply", "fit.ply", "log.txt", "report.json", "thumbnail.png"]
    assert not [p for p in out.rglob("*") if STAGING_MARK in p.name]


def test_the_zero_click_annotation_runs_in_a_batch(manifest, tmp_path):
    """A manifest of a raw scan with no landmarks: clean, annotate (MediaPipe's detection and the proposal, in the
    item process) and fit, on 1 worker. The annotation's landmarks lie near the scan's true ones. The worker closes
    at the end and leaves no process behind."""
    import json

    import numpy as np

    from core.annotation import read_landmarks_json

    raw = manifest.parent / "raw.csv"
    raw.write_text(f"subject,posture,file\ns0,neutral,{manifest.parent / 'scan_0.ply'}\n")
    import psutil

    def alive() -> set[int]:
        found = set()
        for child in psutil.Process().children(recursive=True):
            try:  # multiprocessing's resource tracker lives as long as this process, by design
                if child.status() != psutil.STATUS_ZOMBIE and "resource_tracker" not in " ".join(child.cmdline()):
                    found.add(child.pid)
            except psutil.NoSuchProcess:
                pass
        return found

    before = alive()
    summary = run_batch(raw, tmp_path / "out", ("clean", "annotate", "fit"), workers=1)
    assert (summary.done, summary.failed) == (1, 0)
    # the cluster, its worker and the worker's item process are gone (how fast the worker closes is wall-clock
    # time, which a loaded machine stretches: benchmarks/batch.py prints it)
    assert not alive() - before
    [row] = read_status(tmp_path / "out")
    assert row["verdict"] in ("pass", "check") and 0 < row["distance_mean_mm"] < 1.0, row
    folder = tmp_path / "out" / "items" / "s0" / "neutral"
    assert sorted(p.name for p in folder.iterdir()) == ["annotation.json", "cleaned.ply", "fit.ply", "log.txt",
                                                         "report.json", "thumbnail.png"]
    assert "landmarks detected" in (folder / "log.txt").read_text()
    found = json.loads((folder / "annotation.json").read_text())["landmarks"]
    truth = read_landmarks_json(manifest.parent / "scan_0.truth.json", "mm")
    errors = [np.linalg.norm(np.array(found[name]["position"]) - truth[name]) for name in truth if name in found]
    assert len(errors) == len(truth) and np.median(errors) < 5.0, errors  # 2.5 mm measured
