"""JSON files (no Qt): reading one with one clear error line for a missing, unreadable or malformed file
(:func:`read_json`), writing JSON that is JSON, NaN and infinities as null (:func:`dumps`, :func:`write_json_atomic`),
and checking before the work that an output file can be written where it is asked for (:func:`check_writable`)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from core.errors import OmoteError
from core.safefile import TEXT_FILE_LIMIT, read_text, write_text_atomic


def read_json(path: str | Path, what: str, error: type[Exception] = OmoteError,
              max_bytes: int | None = TEXT_FILE_LIMIT):
    """The parsed content of the JSON file at `path`.

    what : what the file is, for the message ("annotation file", "pipeline file", ...).
    error : the exception class raised (the caller's own OmoteError subclass, or the CLI's usage error):
        ``<path>: no such <what>`` or ``<path>: not a readable <what> (<reason>)``.
    max_bytes : the largest file read; a FIFO, a device or a folder is refused before it is opened
        (:func:`core.safefile.read_text`).
    """
    path = Path(path)
    return parse_json(read_text(path, what, max_bytes, error), f"{path}: ", what, error)


def parse_json(text: str, where: str, what: str, error: type[Exception] = OmoteError):
    """`text` parsed as JSON; `error` (``<where>not a readable <what> (...)``) for malformed, too deeply nested or
    oversized-number content, never a RecursionError or ValueError of the parser."""
    try:
        return json.loads(text)
    except RecursionError:
        raise error(f"{where}not a readable {what} (nested too deeply)") from None
    except ValueError as problem:  # JSONDecodeError, and integers over Python's digit limit
        raise error(f"{where}not a readable {what} ({str(problem)[:200]})") from None


def json_safe(value):
    """`value` with what strict JSON cannot hold made plain: NaN and infinities become None, numpy scalars and
    arrays Python numbers and lists, paths and other objects their text."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        return json_safe(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, (str, int, bool)):
        return value
    return str(value)


def dumps(value, indent: int | None = 1, separators: tuple[str, str] | None = None) -> str:
    """`value` as strict JSON text (:func:`json_safe`: NaN and infinities written as null; never invalid JSON)."""
    return json.dumps(json_safe(value), indent=indent, separators=separators, allow_nan=False)


def check_writable(path: str | Path, what: str, error: type[Exception] = OmoteError) -> Path:
    """`path` if an output can be written there (checked before the work that makes it): not an existing folder,
    and its nearest existing folder writable (folders missing under it are made when writing); `error` otherwise."""
    path = Path(path)
    if path.is_dir():
        raise error(f"{path}: is a folder; give a {what} to write")
    if path.exists() and not os.access(path, os.W_OK):
        raise error(f"{path}: {what} is not writable")
    folder = path.parent
    while not (folder.exists() or folder.is_symlink()) and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise error(f"{path}: cannot write a {what} there ({folder} is not a folder)")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise error(f"{path}: cannot write a {what} there (folder {folder} is not writable)")
    return path


def write_json_atomic(path: str | Path, value, indent: int | None = 1) -> Path:
    """Write `value` as JSON beside `path` and rename it into place (a crash never leaves half a file)."""
    return write_text_atomic(path, dumps(value, indent=indent))
