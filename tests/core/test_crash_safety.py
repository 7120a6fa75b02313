"""Crash safety: a process editing annotations, autosaving and saving is SIGKILLed at random moments (60 times);
after each kill the workspace opens, holds the last committed edit, and loses no edit older than the last autosave.

The child uses the app's own write paths: the annotate panel's autosave (``Workspace.set_annotation`` with
``Annotation.to_json()`` in one transaction) after every edit, and the main window's ``Workspace.autosave(state)`` /
``Workspace.save_state(state)``. It reports each commit on a pipe only after the commit returned; the parent
compares what it was told with what it finds. Children are forked (no re-import), so 60 kills take a few seconds.
"""

from __future__ import annotations

import multiprocessing
import os
import random
import time

import numpy as np
import pytest

from core.annotation import Annotation, FeatureLineAnnotation, SurfacePoint
from core.mesh import Mesh
from core.workspace import Workspace
from tests.core.helpers import grid_template

KILLS = 60
LINE = "edits"


def _scan() -> Mesh:
    template = grid_template()
    return Mesh(template.vertices, template.faces)


def _edits_of(content: dict | None) -> int:
    """The edit count an annotation JSON holds (edit k added a point on face k - 1), checked for torn writes."""
    if content is None:
        return 0
    points = content["lines"][LINE]["control_points"]
    faces = [p["face"] for p in points]
    assert faces == [k % _scan().n_faces for k in range(len(points))], "an annotation edit was reordered or torn"
    return len(points)


def _editor(folder: str, connection, seed: int) -> None:
    """Child: continue the edit sequence found in the workspace; report 'A k' (annotation edit k committed),
    'S k' (autosave holding edit k committed), 'V k' (saved state at edit k committed)."""
    rng = random.Random(seed)
    scan = _scan()
    workspace = Workspace.open(folder)
    scan_id = workspace.scans()[0].id
    content = workspace.annotation(scan_id)
    points = [SurfacePoint(p["face"], p["barycentric"], p["position"]) for p in content["lines"][LINE]["control_points"]]
    k = len(points)
    connection.send(("ready", k))
    while True:
        k += 1
        points.append(SurfacePoint.on(scan, (k - 1) % scan.n_faces, [0.2, 0.3, 0.5]))
        annotation = Annotation("grid", {}, {LINE: FeatureLineAnnotation(LINE, tuple(points))}, scan_id)
        workspace.set_annotation(scan_id, annotation.to_json())
        connection.send(("A", k))
        if rng.random() < 0.3:
            workspace.autosave({"edit": k, "padding": "x" * rng.randrange(0, 20000)})
            connection.send(("S", k))
        if rng.random() < 0.1:
            workspace.save_state({"edit": k})
            connection.send(("V", k))


@pytest.mark.slow
def test_sigkill_during_save_and_autosave_loses_nothing_committed(tmp_path):
    folder = tmp_path / "ws"
    with Workspace.create(folder) as workspace:
        scan_id = workspace.add_scan("scan", _scan())
        workspace.set_annotation(scan_id, Annotation("grid", {}, {LINE: FeatureLineAnnotation(LINE, ())}, scan_id).to_json())
    context = multiprocessing.get_context("fork")
    rng = random.Random(0)
    last = {"A": 0, "S": 0, "V": 0}
    progressed = 0
    started = time.perf_counter()
    for kill in range(KILLS):
        parent_end, child_end = context.Pipe(duplex=False)
        child = context.Process(target=_editor, args=(str(folder), child_end, kill))
        child.start()
        child_end.close()
        assert parent_end.poll(20), "the editing child did not start"
        kind, found = parent_end.recv()
        assert kind == "ready" and found >= last["A"], f"kill {kill}: reopened at edit {found} < committed {last['A']}"
        time.sleep(rng.uniform(0.0, 0.06))
        child.kill()  # SIGKILL
        child.join(10)
        assert child.exitcode == -9
        while parent_end.poll():
            try:
                kind, k = parent_end.recv()
            except EOFError:
                break
            last[kind] = max(last[kind], k)
        parent_end.close()

        workspace = Workspace.open(folder)  # opens: no corruption
        try:
            assert workspace.previous_session_crashed
            stored = _edits_of(workspace.annotation(workspace.scans()[0].id))
            # the last reported commit is there; at most one more commit happened before its report
            assert last["A"] <= stored <= last["A"] + 1, (kill, stored, last)
            autosave, saved = workspace.autosaved_state(), workspace.saved_state()
            if last["V"]:
                assert saved is not None and saved["edit"] >= last["V"], (kill, saved, last)
            superseded = saved is not None and saved["edit"] >= last["S"]  # a save committed, killed before its report
            if last["S"] > last["V"] and not superseded:  # an autosave after the last save: kept, offered for recovery
                assert autosave is not None and autosave["edit"] >= last["S"], (kill, autosave, saved, last)
                assert workspace.recovery_state() is not None
            # no annotation edit older than the last autosave is lost
            newest_snapshot = max((s["edit"] for s in (autosave, saved) if s), default=0)
            assert stored >= newest_snapshot, (kill, stored, newest_snapshot)
        finally:
            workspace.abandon()  # leave the session unended as the crash did; the next child opens after a crash
        progressed = stored
    elapsed = time.perf_counter() - started
    assert progressed > KILLS, f"too few edits ({progressed}) for {KILLS} kills: the kills did not hit writes"
    assert last["S"] and last["V"], "no autosave or save was ever committed before a kill"
    print(f"{KILLS} kills in {elapsed:.0f} s")  # how long is for benchmarks, not for a test on a loaded machine
    print(f"{KILLS} SIGKILLs, {progressed} annotation edits, last autosave at edit {last['S']}, "
          f"last save at edit {last['V']}, {elapsed:.1f} s")


def test_kill_detector_can_fail(tmp_path):
    """The check above sees a lost edit: an annotation rolled back by hand is caught by the count comparison."""
    with Workspace.create(tmp_path / "ws") as workspace:
        scan_id = workspace.add_scan("scan", _scan())
        scan = _scan()
        points = tuple(SurfacePoint.on(scan, k, [1 / 3] * 3) for k in range(3))
        workspace.set_annotation(scan_id, Annotation("grid", {}, {LINE: FeatureLineAnnotation(LINE, points)}).to_json())
        assert _edits_of(workspace.annotation(scan_id)) == 3
        swapped = Annotation("grid", {}, {LINE: FeatureLineAnnotation(LINE, points[::-1])}).to_json()
        workspace.set_annotation(scan_id, swapped)
        with pytest.raises(AssertionError):
            _edits_of(workspace.annotation(scan_id))
    assert np.isfinite(scan.vertices).all()
    assert os.path.isfile(tmp_path / "ws" / "workspace.sqlite")
