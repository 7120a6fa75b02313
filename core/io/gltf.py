"""glTF / GLB checks made before VTK's glTF reader sees a file (it aborts on some broken files)."""

from __future__ import annotations

import struct
from pathlib import Path
from urllib.parse import unquote

from core.errors import MeshError
from core.io.limits import ReadLimits, check_mesh_file, read_mesh_bytes
from core.jsonfile import parse_json
from core.safefile import TEXT_FILE_LIMIT, resolve_inside


_JSON_CHUNK = 0x4E4F534A


def check_gltf_file(path: Path, limits: ReadLimits) -> None:
    """Check a .gltf / .glb file before VTK's reader sees it.

    VTK's glTF reader crashes or prints on a missing or short binary buffer and aborts on JSON that is not an
    object; it follows any buffer or image ``uri``. The JSON (of the .gltf, or the JSON chunk of the .glb) is parsed
    through :func:`core.jsonfile.parse_json` (too deep nesting and oversized numbers are one clear error), and every
    external ``uri`` must name a file inside the glTF file's folder (:func:`core.safefile.resolve_inside`): an
    absolute path or one that climbs out with ``..`` is refused.
    """
    if path.suffix.lower() == ".glb":  # only its JSON chunk is read here, not the binary one
        size = check_mesh_file(path, limits)
        with open(path, "rb") as stream:
            head = stream.read(20)
            if len(head) < 20 or head[:4] != b"glTF":
                raise MeshError(f"{path}: not a GLB file (no glTF magic)")
            length = struct.unpack_from("<I", head, 8)[0]
            if length > size:
                raise MeshError(f"{path}: GLB file is truncated: it declares {length} bytes, the file has {size}")
            chunk_length, chunk_type = struct.unpack_from("<II", head, 12)
            if chunk_type != _JSON_CHUNK or 20 + chunk_length > size or chunk_length > TEXT_FILE_LIMIT:
                raise MeshError(f"{path}: not a GLB file (its first chunk is not a complete JSON chunk)")
            text = stream.read(chunk_length)
    else:
        text = read_mesh_bytes(path, limits)
    try:
        decoded = text.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        raise MeshError(f"{path}: not a glTF file (invalid JSON: {error})") from None
    spec = parse_json(decoded, f"{path}: ", "glTF file: invalid JSON", MeshError)
    if not isinstance(spec, dict):
        raise MeshError(f"{path}: not a glTF file (its JSON is a {type(spec).__name__}, not an object)")
    for key, what in (("buffers", "buffer"), ("images", "image")):
        entries = spec.get(key, [])
        if not isinstance(entries, list) or not all(isinstance(entry, dict) for entry in entries):
            raise MeshError(f"{path}: not a glTF file ({key!r} must be a list of objects)")
        for entry in entries:
            uri = entry.get("uri", "")
            if not isinstance(uri, str):
                raise MeshError(f"{path}: not a glTF file (a {what} 'uri' is not a string)")
            if not uri or uri.startswith("data:"):
                continue
            for name in dict.fromkeys((uri, unquote(uri))):  # as written, and percent-decoded
                target = resolve_inside(path.parent, name, f"{path}: glTF {what} file", MeshError)
            if what == "buffer" and not target.is_file():
                raise MeshError(f"{path}: glTF buffer file {uri} not found")
