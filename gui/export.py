"""Exporting what the Estimate and Animate panels show: posture meshes, contact sheets, GIF and MP4 animations.

No Qt and no VTK here: the panels render images (in the UI thread) and hand them over as (h, w, 3) uint8 arrays.

- :func:`export_postures` writes each posture as a mesh (any of core.io's writable formats, e.g. .ply or .obj), named
  ``<prefix>_<posture>.<ext>``, with the input's uv and texture when it has them.
- :func:`save_contact_sheet` writes a PNG of the grid with a caption strip (what was estimated, how).
- :class:`AnimationWriter` collects frames one at a time (so a panel can render frame by frame from a QTimer without
  blocking the UI) and writes a GIF (pillow) or an MP4 (imageio + imageio-ffmpeg, H.264).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from core.errors import OmoteError
from core.io import write_mesh
from core.mesh import Mesh

ANIMATION_SUFFIXES = (".gif", ".mp4")


def export_postures(folder: str | Path, shapes: Mapping[str, np.ndarray], faces: np.ndarray, suffix: str = ".ply",
                    prefix: str = "estimate", uv: np.ndarray | None = None,
                    texture: np.ndarray | None = None, colors: np.ndarray | None = None) -> list[Path]:
    """Write every posture's shape as ``folder/<prefix>_<posture><suffix>`` (with the texture, or the per-vertex
    `colors` (N, 3) uint8 of a face from a photograph); returns the paths written."""
    folder = Path(folder)
    suffix = suffix if suffix.startswith(".") else f".{suffix}"
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for posture, vertices in shapes.items():
        mesh = Mesh(np.asarray(vertices, dtype=np.float64), faces, uv=uv, texture=texture, colors=colors)
        paths.append(write_mesh(folder / f"{prefix}_{posture}{suffix}", mesh))
    return paths


def save_contact_sheet(path: str | Path, image: np.ndarray, caption: str = "") -> Path:
    """Write the grid `image` ((h, w, 3|4) uint8) as a PNG, with `caption` in a strip below it."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise OmoteError(f"{path}: a contact sheet is a .png file")
    picture = Image.fromarray(np.ascontiguousarray(image[..., :3], dtype=np.uint8))
    if caption:
        lines = caption.splitlines()
        strip = 8 + 16 * len(lines)
        sheet = Image.new("RGB", (picture.width, picture.height + strip), "white")
        sheet.paste(picture, (0, 0))
        draw = ImageDraw.Draw(sheet)
        for i, line in enumerate(lines):
            draw.text((8, picture.height + 4 + 16 * i), line, fill=(30, 30, 30))
        picture = sheet
    path.parent.mkdir(parents=True, exist_ok=True)
    picture.save(path, format="PNG")
    return path


def mp4_available() -> bool:
    try:
        import imageio_ffmpeg  # noqa: F401
        import imageio.v2  # noqa: F401
    except ImportError:
        return False
    return True


class AnimationWriter:
    """Collect frames, then write them as a GIF or MP4 (by the suffix of `path`).

    fps : frames per second of the file.
    """

    def __init__(self, path: str | Path, fps: float = 25.0) -> None:
        self.path = Path(path)
        self.suffix = self.path.suffix.lower()
        if self.suffix not in ANIMATION_SUFFIXES:
            raise OmoteError(f"{self.path}: animations are written as {' or '.join(ANIMATION_SUFFIXES)}")
        if self.suffix == ".mp4" and not mp4_available():
            raise OmoteError("writing MP4 needs the imageio and imageio-ffmpeg packages; save as .gif instead")
        if fps <= 0:
            raise OmoteError(f"frames per second must be positive, got {fps}")
        self.fps = float(fps)
        self._frames: list[Image.Image] = []
        self._size: tuple[int, int] | None = None

    @property
    def n_frames(self) -> int:
        return len(self._frames)

    def add(self, image: np.ndarray) -> None:
        picture = Image.fromarray(np.ascontiguousarray(np.asarray(image)[..., :3], dtype=np.uint8))
        if self._size is None:
            self._size = picture.size
        elif picture.size != self._size:
            picture = picture.resize(self._size)
        self._frames.append(picture)

    def write(self) -> Path:
        if not self._frames:
            raise OmoteError("no frames to write")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.suffix == ".gif":
            # one shared palette keeps the faces from flickering between frames
            palette = self._frames[len(self._frames) // 2].quantize(colors=255, method=Image.Quantize.MEDIANCUT)
            frames = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in self._frames]
            frames[0].save(self.path, save_all=True, append_images=frames[1:], loop=0,
                           duration=int(round(1000 / self.fps)), optimize=False, disposal=1)
        else:
            import imageio.v2 as imageio

            width, height = self._size
            width, height = width - width % 16, height - height % 16  # H.264 wants macro-block sizes
            with imageio.get_writer(self.path, fps=self.fps, codec="libx264", quality=7, macro_block_size=16,
                                    ffmpeg_log_level="error") as writer:
                for frame in self._frames:
                    writer.append_data(np.asarray(frame)[:height, :width])
        return self.path
