"""The review queue of a batch folder (core.batch_review): items, decisions in the reviews table, unsafe rows."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from core.batch import read_status
from core.batch_review import (
    BatchFolder,
    BatchReviewError,
    Review,
    filter_items,
    load_item_job,
)
from core.progress import run
from tests.core.batch_folders import scan_transform


def test_items_list_state_verdict_and_review(batch):
    items = BatchFolder.open(batch).items()
    assert [(i.key, i.state, i.verdict, i.review_state) for i in items] == [
        ("s0/neutral", "done", "pass", "unreviewed"), ("s1/neutral", "done", "check", "unreviewed"),
        ("s2/neutral", "failed", None, "unreviewed")]
    assert items[2].error == "s2.ply: not a PLY file"


def test_a_review_is_stored_read_back_replaced_and_cleared(batch):
    folder = BatchFolder.open(batch)
    folder.set_review("s1", "neutral", Review("rejected", "chin clipped", 1000.0))
    folder.set_review("s0", "neutral", Review("approved"))
    again = BatchFolder.open(batch)  # as reopened: only what is on disk
    assert again.review("s1", "neutral") == Review("rejected", "chin clipped", 1000.0)
    approved = again.review("s0", "neutral")
    assert approved.decision == "approved" and approved.note == "" and approved.reviewed > 1e9  # stamped now
    again.set_review("s1", "neutral", Review("approved", "fine after all", 2000.0))
    assert BatchFolder.open(batch).review("s1", "neutral") == Review("approved", "fine after all", 2000.0)
    again.set_review("s1", "neutral", None)
    assert BatchFolder.open(batch).review("s1", "neutral") is None
    with sqlite3.connect(batch / "batch.sqlite") as table:  # a table of its own; the batch's items untouched
        assert table.execute("SELECT subject, decision FROM reviews").fetchall() == [("s0", "approved")]
    assert [row["state"] for row in read_status(batch)] == ["done", "done", "failed"]


def test_filters_by_verdict_and_review(batch):
    folder = BatchFolder.open(batch)
    folder.set_review("s0", "neutral", Review("approved"))
    items = folder.items()
    assert [i.subject for i in filter_items(items, verdict="check")] == ["s1"]
    assert [i.subject for i in filter_items(items, verdict="failed")] == ["s2"]
    assert [i.subject for i in filter_items(items, review="unreviewed")] == ["s1", "s2"]
    assert [i.subject for i in filter_items(items, verdict="pass", review="approved")] == ["s0"]
    assert filter_items(items, verdict="fail") == []
    with pytest.raises(BatchReviewError, match="verdict filter 'great'"):
        filter_items(items, verdict="great")


def test_bad_decisions_and_unknown_items_are_refused(batch):
    folder = BatchFolder.open(batch)
    with pytest.raises(BatchReviewError, match="one of approved, rejected"):
        Review("maybe")
    with pytest.raises(BatchReviewError, match="no item s9/neutral"):
        folder.set_review("s9", "neutral", Review("approved"))
    with pytest.raises(BatchReviewError, match="s2/neutral failed: it has no fit to approve"):
        folder.set_review("s2", "neutral", Review("approved"))
    folder.set_review("s2", "neutral", Review("rejected", "rescan"))  # a failed item can be rejected
    assert folder.review("s2", "neutral").note == "rescan"


def test_a_folder_that_is_not_a_batch_is_refused(tmp_path):
    with pytest.raises(BatchReviewError, match="not a folder"):
        BatchFolder.open(tmp_path / "missing")
    with pytest.raises(BatchReviewError, match="not a batch folder .*no batch.sqlite"):
        BatchFolder.open(tmp_path)
    assert not (tmp_path / "batch.sqlite").exists()  # opening never creates the table
    (tmp_path / "batch.sqlite").write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(BatchReviewError, match="not a batch table"):
        BatchFolder.open(tmp_path)
    other = tmp_path / "other"
    other.mkdir()
    sqlite3.connect(other / "batch.sqlite").execute("CREATE TABLE fits (id INTEGER)").connection.close()
    with pytest.raises(BatchReviewError, match="no items table"):
        BatchFolder.open(other)


@pytest.mark.parametrize("subject", ["../escape", "/etc", "a/../../b", ".."])
def test_a_row_naming_a_path_out_of_the_folder_is_refused(batch, subject):
    with sqlite3.connect(batch / "batch.sqlite") as table:
        table.execute("UPDATE items SET subject = ? WHERE subject = 's1'", (subject,))
    folder = BatchFolder.open(batch)
    with pytest.raises(BatchReviewError, match="item subject .* is not allowed"):
        folder.items()
    with pytest.raises(BatchReviewError, match="is not allowed"):
        folder.item_folder(subject, "neutral")


def test_a_symbolic_link_out_of_the_folder_is_refused(batch, tmp_path):
    outside = tmp_path / "outside"
    (outside / "neutral").mkdir(parents=True)
    (batch / "items" / "s3").symlink_to(outside)
    with pytest.raises(BatchReviewError, match="leads out of the batch folder"):
        BatchFolder.open(batch).item_folder("s3", "neutral")


def test_an_item_loads_with_its_fit_in_the_scan_frame_and_its_residuals(batch):
    folder = BatchFolder.open(batch)
    item = folder.items()[1]
    content = run(load_item_job(folder, item))
    assert content.qa["verdict"] == "check" and content.qa["reasons"] == ["surface distance p95 1.20 mm above 1.00 mm"]
    to_scan = scan_transform(1)
    assert np.allclose(content.template_to_scan, to_scan)
    from core.template import load_template

    template = load_template("default")
    expected = np.asarray(template.vertices) @ to_scan[:3, :3].T + to_scan[:3, 3]
    assert np.allclose(content.fit_vertices, expected, atol=1e-4)
    measured = content.residual_mm[np.isfinite(content.residual_mm)]
    assert len(measured) > 1000
    assert np.median(measured) < 1e-3 and 1.0 < measured.max() <= 2.0 + 1e-3  # zero but for the 2 mm bump


def test_a_failed_item_loads_without_meshes(batch):
    folder = BatchFolder.open(batch)
    content = run(load_item_job(folder, folder.items()[2]))
    assert content.scan is None and content.fit_vertices is None and content.residual_mm is None
    assert content.qa is None
