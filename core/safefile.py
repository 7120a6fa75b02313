"""Files that stay where they belong: containment, bounded reads and atomic outputs (no Qt).

One mechanism for every reader and writer of Omote:

* :func:`resolve_inside` resolves a path written inside a file (a glTF buffer, a workspace row's mesh file, a
  template's mesh, a subject id) against that file's own folder, and refuses anything that would leave it.
* :func:`check_regular_file` refuses what is not a regular file (a FIFO, a device such as /dev/zero, a folder) and a
  file over a size limit, before a byte is read; :func:`read_text` and :func:`read_bytes` read such a file whole.
* :func:`atomic_file` and :func:`atomic_folder` write an output beside its target under a hidden staging name and
  rename it into place only when it is complete, so a failed or killed command leaves nothing new behind;
  :func:`remove_stale_staging` removes the staging left by a command that was killed.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import stat
import time
from pathlib import Path
from typing import Iterator

from core.errors import OmoteError

TEXT_FILE_LIMIT = 64 * 1024 * 1024
"""The largest text file (JSON, CSV, pipeline, manifest) read whole, in bytes."""

STAGING_MARK = ".omote-staging-"
"""Part of the name of every staging file and folder: ``.<target name>.omote-staging-<pid>``."""

STALE_AFTER_S = 86400.0
"""A staging entry whose writer is gone, or older than this (seconds), is stale; the others are kept."""


def resolve_inside(folder: str | Path, name: str | os.PathLike, what: str,
                   error: type[Exception] = OmoteError) -> Path:
    """`name` (as written inside a file) resolved inside `folder`, or `error` if it would leave it.

    Absolute paths, ``..`` that climbs out, and symbolic links that point out are all refused: a file never reaches
    outside its own folder.
    """
    text = os.fspath(name)
    if not isinstance(text, str) or not text or "\x00" in text:
        raise error(f"{what} {text!r} is not a valid file name")
    root = Path(folder).resolve()
    if Path(text).is_absolute() or text.startswith(("\\", "/")) or (len(text) > 1 and text[1] == ":"):
        raise error(f"{what} {text!r} is an absolute path; it must be a path inside {root}")
    resolved = (root / text).resolve()
    if resolved != root and root not in resolved.parents:
        raise error(f"{what} {text!r} leads outside {root}; it must be a path inside that folder")
    return resolved


def is_inside(path: str | Path, folder: str | Path) -> bool:
    """Whether `path` (resolved) is `folder` or lies under it."""
    root = Path(folder).resolve()
    resolved = Path(path).resolve()
    return resolved == root or root in resolved.parents


def check_regular_file(path: str | Path, what: str, max_bytes: int | None = TEXT_FILE_LIMIT,
                       error: type[Exception] = OmoteError) -> int:
    """The size of the regular file at `path`; `error` if it is missing, not a regular file or over `max_bytes`."""
    path = Path(path)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except OSError as problem:
        raise error(f"{path}: not a readable {what} ({problem.strerror or problem})") from None
    if stat.S_ISDIR(info.st_mode):
        raise error(f"{path}: is a folder, not a {what}")
    if not stat.S_ISREG(info.st_mode):
        raise error(f"{path}: not a regular file (a pipe, socket or device); give a {what} on disk")
    if max_bytes is not None and info.st_size > max_bytes:
        raise error(f"{path}: {what} of {info.st_size:,} bytes is larger than the limit of {max_bytes:,} bytes")
    return info.st_size


def read_bytes(path: str | Path, what: str, max_bytes: int | None = TEXT_FILE_LIMIT,
               error: type[Exception] = OmoteError) -> bytes:
    """The whole content of a regular file of at most `max_bytes` (checked before and while reading)."""
    size = check_regular_file(path, what, max_bytes, error)
    try:
        with open(path, "rb") as stream:
            # a buffer of the file's own size (one more byte tells a file that grew past the limit meanwhile)
            data = stream.read() if max_bytes is None else stream.read(min(size, max_bytes) + 1)
    except OSError as problem:
        raise error(f"{path}: not a readable {what} ({problem.strerror or problem})") from None
    if max_bytes is not None and len(data) > max_bytes:
        raise error(f"{path}: {what} is larger than the limit of {max_bytes:,} bytes")
    return data


def read_text(path: str | Path, what: str, max_bytes: int | None = TEXT_FILE_LIMIT,
              error: type[Exception] = OmoteError) -> str:
    """The whole UTF-8 text of a regular file of at most `max_bytes`."""
    data = read_bytes(path, what, max_bytes, error)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as problem:
        raise error(f"{path}: not a readable {what} (not UTF-8 text: {problem.reason} at byte {problem.start})") from None


def staging_path(target: str | Path) -> Path:
    """A hidden name beside `target` for writing it before it is renamed into place."""
    target = Path(target)
    return target.with_name(f".{target.name}{STAGING_MARK}{os.getpid()}-{time.monotonic_ns() % 10**9}")


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


@contextlib.contextmanager
def atomic_file(target: str | Path) -> Iterator[Path]:
    """Yield a staging path beside `target`; rename it onto `target` when the block ends without an exception.

    On any exception (or a kill, see :func:`remove_stale_staging`) the staging file is removed and `target` is left
    as it was.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = staging_path(target)
    try:
        yield staging
        if not staging.exists():
            raise OmoteError(f"{target}: nothing was written")
        os.replace(staging, target)
    finally:
        if staging.exists() or staging.is_symlink():
            _remove(staging)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write UTF-8 `text` beside `path` and rename it into place (:func:`atomic_file`): a crash never leaves half a
    file, a failure leaves the old one."""
    path = Path(path)
    with atomic_file(path) as staging:
        staging.write_text(text, encoding="utf-8")
    return path


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one step (Linux renameat2 RENAME_EXCHANGE); False where that is not available."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    result = renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    return result == 0


def replace_folder(staging: Path, target: Path) -> None:
    """Put the complete folder `staging` at `target`, replacing what is there with no moment where nothing is."""
    if not target.exists():
        os.replace(staging, target)
        return
    if _exchange(staging, target):
        _remove(staging)  # now holds the old content
        return
    retired = target.with_name(f".{target.name}{STAGING_MARK}old-{os.getpid()}")
    os.replace(target, retired)
    os.replace(staging, target)
    _remove(retired)


@contextlib.contextmanager
def atomic_folder(target: str | Path) -> Iterator[Path]:
    """Yield an empty staging folder beside `target`; put it at `target` when the block ends without an exception.

    An existing `target` is replaced as a whole (nothing stale of it stays); on any exception the staging folder is
    removed and `target` is left as it was.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_staging(target.parent)
    staging = staging_path(target)
    staging.mkdir()
    try:
        yield staging
        replace_folder(staging, target)
    finally:
        if staging.exists():
            _remove(staging)


def refuse_foreign_folder(folder: str | Path, marker: str, what: str, error: type[Exception] = OmoteError) -> None:
    """Before replacing `folder` as a whole (:func:`atomic_folder`): refuse unless it is missing, empty, or `what`
    (it holds the file `marker`), so an output never replaces a folder of something else."""
    folder = Path(folder)
    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        raise error(f"{folder} exists and is not a folder; refusing to replace it")
    if folder.exists() and not (folder / marker).is_file() and any(folder.iterdir()):
        raise error(f"{folder} exists and is not {what}; refusing to replace it")


def _writer_alive(name: str) -> bool:
    tail = name.split(STAGING_MARK, 1)[1]
    pid_text = tail.split("-", 1)[0]
    if not pid_text.isdigit():
        return False
    pid = int(pid_text)
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return not _zombie(pid)


def _zombie(pid: int) -> bool:
    """Whether process `pid` has ended and waits only to be reaped (Linux: its state in /proc; elsewhere False). A
    killed writer's process is a zombie until its parent (or init) reaps it; os.kill(pid, 0) still finds it."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return fields.rpartition(")")[2].split()[:1] in (["Z"], ["X"])


def remove_stale_staging(folder: str | Path) -> list[Path]:
    """Remove staging files and folders in `folder` left by writers that are gone (killed); the paths removed."""
    folder = Path(folder)
    removed = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return removed
    for entry in entries:
        if STAGING_MARK not in entry.name or not entry.name.startswith("."):
            continue
        try:
            age = time.time() - entry.lstat().st_mtime
        except OSError:
            continue
        if age < STALE_AFTER_S and _writer_alive(entry.name):
            continue
        _remove(entry)
        removed.append(entry)
    return removed
