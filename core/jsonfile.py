"""Reading a JSON file with one clear error line for a missing, unreadable or malformed file (no Qt)."""

from __future__ import annotations

import json
from pathlib import Path

from core.errors import OmoteError


def read_json(path: str | Path, what: str, error: type[Exception] = OmoteError):
    """The parsed content of the JSON file at `path`.

    what : what the file is, for the message ("annotation file", "pipeline file", ...).
    error : the exception class raised (the caller's own OmoteError subclass, or the CLI's usage error):
        ``<path>: no such <what>`` or ``<path>: not a readable <what> (<reason>)``.
    """
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as problem:
        raise error(f"{path}: not a readable {what} ({problem})") from None


def write_json_atomic(path: str | Path, value, indent: int | None = 1) -> Path:
    """Write `value` as JSON beside `path` and rename it into place (a crash never leaves half a file)."""
    import os
    import tempfile

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, staging = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            json.dump(value, stream, indent=indent, allow_nan=False)
        os.replace(staging, path)
    except BaseException:
        Path(staging).unlink(missing_ok=True)
        raise
    return path
