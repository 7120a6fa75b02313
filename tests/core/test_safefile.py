"""core.safefile: the one mechanism for containment, bounded reads and atomic outputs."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from core.errors import OmoteError
from core.safefile import (
    STAGING_MARK,
    atomic_file,
    atomic_folder,
    check_regular_file,
    read_text,
    remove_stale_staging,
    resolve_inside,
)


def test_resolve_inside_refuses_absolute_climbing_and_linked_paths(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "ok.bin").write_bytes(b"x")
    assert resolve_inside(tmp_path, "sub/ok.bin", "buffer") == (tmp_path / "sub" / "ok.bin").resolve()
    assert resolve_inside(tmp_path, "sub/../sub/ok.bin", "buffer").name == "ok.bin"
    (tmp_path / "out").symlink_to("/etc")
    for name, why in (("/etc/passwd", "absolute"), ("../x", "leads outside"), ("sub/../../x", "leads outside"),
                      ("out/passwd", "leads outside"), ("", "not a valid"), ("a\x00b", "not a valid")):
        with pytest.raises(OmoteError, match=why):
            resolve_inside(tmp_path, name, "buffer")


def test_only_regular_files_under_the_limit_are_read(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for path, why in ((fifo, "not a regular file"), ("/dev/zero", "not a regular file"), (tmp_path, "is a folder"),
                      (tmp_path / "none.json", "no such")):
        with pytest.raises(OmoteError, match=why):
            read_text(path, "manifest")  # returns at once: a FIFO is never opened
    big = tmp_path / "big.json"
    big.write_bytes(b" " * 2000)
    assert check_regular_file(big, "file", 2000) == 2000
    with pytest.raises(OmoteError, match="larger than the limit of 1,000 bytes"):
        read_text(big, "file", max_bytes=1000)
    (tmp_path / "latin.txt").write_bytes(b"caf\xe9")
    with pytest.raises(OmoteError, match="not UTF-8"):
        read_text(tmp_path / "latin.txt", "file")


def test_atomic_file_leaves_the_old_content_on_failure_and_no_staging(tmp_path):
    target = tmp_path / "fit.ply"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_file(target) as staging:
            staging.write_text("half")
            raise RuntimeError("killed mid-write")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["fit.ply"]
    with atomic_file(target) as staging:
        assert staging.parent == tmp_path and staging.name.startswith(".fit.ply" + STAGING_MARK)
        staging.write_text("new")
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["fit.ply"]
    with pytest.raises(OmoteError, match="nothing was written"):
        with atomic_file(tmp_path / "never.ply"):
            pass
    assert not (tmp_path / "never.ply").exists()


def test_atomic_folder_replaces_the_whole_folder_or_nothing(tmp_path):
    target = tmp_path / "estimate"
    target.mkdir()
    (target / "stale_posture.ply").write_text("from an earlier run")
    with pytest.raises(ValueError):
        with atomic_folder(target) as staging:
            (staging / "neutral.ply").write_text("half")
            raise ValueError("failed")
    assert sorted(p.name for p in target.iterdir()) == ["stale_posture.ply"]
    with atomic_folder(target) as staging:
        (staging / "neutral.ply").write_text("new")
    assert sorted(p.name for p in target.iterdir()) == ["neutral.ply"]  # nothing stale of the old folder stays
    assert sorted(p.name for p in tmp_path.iterdir()) == ["estimate"]


def test_staging_of_a_killed_writer_is_removed_and_a_live_writers_is_kept(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    left = tmp_path / f".db{STAGING_MARK}{dead}-1"
    left.mkdir()
    (left / "shapes.npy").write_bytes(b"\0" * 100)
    mine = tmp_path / f".other{STAGING_MARK}{os.getpid()}-2"
    mine.write_text("being written")
    keep = tmp_path / "database"
    keep.mkdir()
    assert remove_stale_staging(tmp_path) == [left]
    assert mine.exists() and keep.exists() and not left.exists()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="zombies are read from /proc")
def test_staging_of_a_killed_writer_not_yet_reaped_is_removed(tmp_path):
    """A writer killed with its parent is a zombie until init reaps it (os.kill(pid, 0) still finds it): its
    staging is stale all the same (a batch run again right after a killed one left an item's staging folder)."""
    import signal
    import time
    from pathlib import Path

    writer = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        left = tmp_path / f".item{STAGING_MARK}{writer.pid}-1"
        left.mkdir()
        assert remove_stale_staging(tmp_path) == []  # its writer is alive
        os.kill(writer.pid, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while Path(f"/proc/{writer.pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z":
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert remove_stale_staging(tmp_path) == [left] and not left.exists()  # killed, not yet reaped
    finally:
        writer.kill()
        writer.wait()
