"""Reading a JSON file with one clear error line for a missing, unreadable or malformed file (no Qt)."""

from __future__ import annotations

import json
from pathlib import Path

from core.errors import OmoteError
from core.safefile import TEXT_FILE_LIMIT, atomic_file, read_text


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
        raise error(f"{where}not a readable {what} ({problem})") from None


def write_json_atomic(path: str | Path, value, indent: int | None = 1) -> Path:
    """Write `value` as JSON beside `path` and rename it into place (a crash never leaves half a file)."""
    path = Path(path)
    with atomic_file(path) as staging:
        with open(staging, "w", encoding="utf-8") as stream:
            json.dump(value, stream, indent=indent, allow_nan=False)
    return path
