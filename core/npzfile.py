"""Reading ``.npz`` archives (shape models, estimated shapes) with every declared size checked before loading (no Qt).

``np.load`` trusts an archive: a zip member that inflates to gigabytes (a zip bomb) or a ``.npy`` header declaring
10^13 values allocates before anything is checked, and ends in a MemoryError. :func:`read_npz` reads the zip's
central directory (each member's uncompressed size) and each member's ``.npy`` header (shape and dtype, through
``numpy.lib.format``) first, and refuses what is over the limit, inconsistent or holds Python objects, with one
clear error line; only then are the arrays loaded (``allow_pickle=False``). The zip reader never inflates a member
past its declared size, so the declared sizes bound the memory used.
"""

from __future__ import annotations

import math
import tokenize
import zipfile
import zlib
from pathlib import Path

import numpy as np

from core.errors import OmoteError
from core.safefile import check_regular_file

NPZ_LIMIT = 4 * 1024**3
"""The largest total uncompressed size of an archive's arrays, in bytes."""


_BROKEN = (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, OSError, ValueError, EOFError, NotImplementedError,
           OverflowError, RuntimeError, SyntaxError, tokenize.TokenError, MemoryError)
"""What numpy and zipfile raise on a broken archive or header (a garbled .npy header reaches Python's tokenizer)."""


def _read_header(member, version: tuple[int, int]):
    if version == (1, 0):
        return np.lib.format.read_array_header_1_0(member)
    if version == (2, 0):
        return np.lib.format.read_array_header_2_0(member)
    reader = getattr(np.lib.format, "_read_array_header", None)  # version 3.0 (utf-8 field names)
    if reader is None:
        raise ValueError(f"unsupported .npy format version {version}")
    return reader(member, version)


def check_npz(path: str | Path, what: str, error: type[Exception] = OmoteError,
              max_bytes: int = NPZ_LIMIT) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """name -> (shape, dtype) of every array in the archive at `path`, all checked against `max_bytes`.

    `error` (``<path>: not a readable <what> (...)`` or ``<path>: <what> ... over the limit``) for a missing, non-regular
    or broken file, a member that is not a ``.npy`` array, an array of Python objects, a header that declares more
    values than its member holds, or a total over `max_bytes`.
    """
    path = Path(path)
    check_regular_file(path, what, max_bytes, error)
    declared: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
            total = sum(info.file_size for info in members)
            if total > max_bytes:
                raise error(f"{path}: {what} inflates to {total:,} bytes, over the limit of {max_bytes:,} bytes")
            for info in members:
                if not info.filename.endswith(".npy"):
                    raise error(f"{path}: unreadable {what} (member {info.filename[:80]!r} is not a .npy array)")
                with archive.open(info) as member:
                    version = np.lib.format.read_magic(member)
                    shape, _, dtype = _read_header(member, version)
                    header_bytes = member.tell()
                if dtype.hasobject:
                    raise error(f"{path}: unreadable {what} (array {info.filename[:-4]!r} holds Python objects)")
                values = math.prod(shape)
                if values * dtype.itemsize > info.file_size - header_bytes:
                    raise error(f"{path}: unreadable {what} (array {info.filename[:-4]!r} declares {values:,} "
                                f"values of {dtype.itemsize} bytes, its member holds "
                                f"{max(info.file_size - header_bytes, 0):,} bytes)")
                declared[info.filename[:-4]] = (tuple(shape), dtype)
    except _BROKEN as problem:
        raise error(f"{path}: unreadable {what} ({type(problem).__name__}: {str(problem)[:200]})") from None
    return declared


def check_npy(path: str | Path, what: str, error: type[Exception] = OmoteError,
              max_bytes: int | None = NPZ_LIMIT, exact: bool = False,
              dtype: np.dtype | str | None = None) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) of the ``.npy`` file at `path` from its header, checked against the file's size and
    `max_bytes` before it is loaded (or memory-mapped): `error` for a FIFO, a header declaring more values than the
    file holds, Python objects, or a broken header. `exact`: also the file holds no more than its header declares
    (no padding, nothing appended) and is in C order, as a file to memory-map must be. `dtype`: the one dtype
    accepted."""
    path = Path(path)
    size = check_regular_file(path, what, max_bytes, error)
    try:
        with open(path, "rb") as stream:
            version = np.lib.format.read_magic(stream)
            shape, fortran_order, found = _read_header(stream, version)
            header_bytes = stream.tell()
    except _BROKEN as problem:
        raise error(f"{path}: unreadable {what} ({type(problem).__name__}: {str(problem)[:200]})") from None
    if found.hasobject:
        raise error(f"{path}: unreadable {what} (it holds Python objects)")
    if dtype is not None and found != np.dtype(dtype):
        raise error(f"{path}: {what} of dtype {found}, expected {np.dtype(dtype)}")
    values = math.prod(shape)
    held = size - header_bytes
    if values * found.itemsize > held:
        raise error(f"{path}: unreadable {what} (its header declares {values:,} values of {found.itemsize} bytes, the "
                    f"file holds {held:,} bytes)")
    if exact and values * found.itemsize != held:
        raise error(f"{path}: unreadable {what} ({held - values * found.itemsize:,} bytes after the {values:,} values "
                    "its header declares: padded or appended to)")
    if exact and fortran_order:
        raise error(f"{path}: unreadable {what} (Fortran order; expected C order)")
    return tuple(shape), found


def read_npz(path: str | Path, what: str, error: type[Exception] = OmoteError,
             max_bytes: int = NPZ_LIMIT) -> dict[str, np.ndarray]:
    """The arrays of the archive at `path` (name -> array), after :func:`check_npz`; never a MemoryError of a
    lying archive, never a pickle."""
    path = Path(path)
    check_npz(path, what, error, max_bytes)
    try:
        with np.load(path, allow_pickle=False) as archive:
            return {name: archive[name] for name in archive.files}
    except _BROKEN as problem:
        raise error(f"{path}: unreadable {what} ({type(problem).__name__}: {str(problem)[:200]})") from None
