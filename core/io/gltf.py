"""glTF / GLB checks made before VTK's glTF reader sees a file (it aborts on some broken files)."""

from __future__ import annotations

import json
import struct
from pathlib import Path

from core.errors import MeshError


def check_gltf_file(path: Path) -> None:
    """glTF readers crash or print on a missing or short binary buffer; check the JSON part first."""
    raw = path.read_bytes()
    if path.suffix.lower() == ".glb":
        if len(raw) < 20 or raw[:4] != b"glTF":
            raise MeshError(f"{path}: not a GLB file (no glTF magic)")
        length = struct.unpack_from("<I", raw, 8)[0]
        if length > len(raw):
            raise MeshError(f"{path}: GLB file is truncated: it declares {length} bytes, the file has {len(raw)}")
        return
    try:
        spec = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise MeshError(f"{path}: not a glTF file (invalid JSON: {error})") from None
    if not isinstance(spec, dict):
        raise MeshError(f"{path}: not a glTF file (its JSON is a {type(spec).__name__}, not an object)")
    buffers = spec.get("buffers", [])
    for buffer in buffers if isinstance(buffers, list) else [None]:
        if not isinstance(buffer, dict):
            raise MeshError(f"{path}: not a glTF file ('buffers' must be a list of objects)")
        uri = buffer.get("uri", "")
        if not isinstance(uri, str):
            raise MeshError(f"{path}: not a glTF file (a buffer 'uri' is not a string)")
        if uri and not uri.startswith("data:") and not (path.parent / uri).is_file():
            raise MeshError(f"{path}: glTF buffer file {uri} not found")


