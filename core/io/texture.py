"""Texture images beside a mesh file: reading (with a clear error) and writing."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from core.errors import MeshError
from core.safefile import resolve_inside


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


Staged = Callable[[Path], Path]
"""Where a writer writes the file it means to put at a path (:func:`core.io.write_mesh` stages every output)."""


def as_is(target: Path) -> Path:
    """Write `target` itself (a writer called directly, not through :func:`core.io.write_mesh`)."""
    return target


def load_texture(path: Path, image_path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # over twice that size is an error
            with Image.open(image_path) as image:
                image = image.convert("RGBA" if image.mode in ("RGBA", "LA", "P") and "A" in image.getbands()
                                      else "RGB")
                return np.asarray(image, dtype=np.uint8)
    except (OSError, UnidentifiedImageError, Image.DecompressionBombError) as error:
        raise MeshError(f"{path}: texture image {image_path} is not readable ({error})") from None


def texture_or_warning(path: Path, name: str, warnings: list[str]) -> np.ndarray | None:
    """The texture image `name` (as written in the mesh file `path`), or None and a warning when it is missing or
    lies outside the mesh file's folder (a mesh file never reaches outside its folder)."""
    try:
        image_path = resolve_inside(path.parent, name, "texture image", MeshError)
    except MeshError as refused:
        warnings.append(f"{refused}; the mesh is read without its texture")
        return None
    if image_path.is_file():
        return load_texture(path, image_path)
    warnings.append(f"texture image {image_path} not found; the mesh is read without its texture")
    return None


def save_texture(path: Path, texture: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(texture).save(path, format="PNG")

