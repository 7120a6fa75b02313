""".npz archives (shape models, estimates) are checked before they are loaded (issue 15): a zip bomb, a header
declaring 10^13 values, an array of Python objects or a FIFO give one clear error, never a MemoryError or a hang."""

from __future__ import annotations

import io
import os
import time
import zipfile

import numpy as np
import pytest

from core.errors import ModelError, OmoteError
from core.npzfile import check_npz, read_npz
from core.pca import ShapeModel


def _model(tmp_path):
    rng = np.random.default_rng(3)
    return ShapeModel.from_shapes(rng.normal(size=(6, 10, 3)), 3).save(tmp_path / "model.npz")


def _replace_member(path, name: str, content: bytes) -> None:
    with zipfile.ZipFile(path) as archive:
        members = {info.filename: archive.read(info) for info in archive.infolist()}
    members[name] = content
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        for member, data in members.items():
            archive.writestr(member, data)


def _npy_header(shape, descr="<f8") -> bytes:
    stream = io.BytesIO()
    np.lib.format.write_array_header_1_0(stream, {"descr": descr, "fortran_order": False, "shape": shape})
    return stream.getvalue()


def test_a_model_round_trips_through_the_checked_reader(tmp_path):
    path = _model(tmp_path)
    declared = check_npz(path, "model file")
    assert declared["components"][0] == (3, 30) and declared["mean"][1] == np.float64
    assert ShapeModel.load(path).n_components == 3


def test_a_header_declaring_1e13_values_is_a_clear_error(tmp_path):
    path = _model(tmp_path)
    _replace_member(path, "mean.npy", _npy_header((10**13,)) + b"\0" * 64)
    with pytest.raises(ModelError, match=r"model.npz: unreadable model file \(array 'mean' declares "
                                         r"10,000,000,000,000 values of 8 bytes"):
        ShapeModel.load(path)


def test_a_zip_bomb_is_refused_by_its_declared_size(tmp_path):
    """16 MB of zeros compress to ~16 KB; with a limit of 4 MB the archive is refused before anything inflates (the
    default limit does the same for the issue's 6 MB archive inflating to 6 GB)."""
    path = tmp_path / "bomb.npz"
    np.savez_compressed(path, mean=np.zeros(2 * 1024**2))
    assert path.stat().st_size < 1024**2
    started = time.monotonic()
    with pytest.raises(OmoteError, match=r"bomb.npz: estimate file inflates to 16,777,\d+ bytes, over the limit of "
                                         r"4,194,304 bytes"):
        read_npz(path, "estimate file", max_bytes=4 * 1024**2)
    assert time.monotonic() - started < 1.0
    assert read_npz(path, "estimate file")["mean"].shape == (2 * 1024**2,)


@pytest.mark.parametrize("content, message", [
    (b"\x93NUMPY\x01\x00" + b"\xff" * 20, "unreadable model file"),
    (None, "holds Python objects"),
])
def test_broken_or_pickled_members_are_refused(tmp_path, content, message):
    path = _model(tmp_path)
    if content is None:
        content = _npy_header((2,), descr="|O") + b"\0" * 16
    _replace_member(path, "mean.npy", content)
    with pytest.raises(ModelError, match=message):
        ShapeModel.load(path)


def test_a_member_that_is_not_an_array_and_a_missing_array(tmp_path):
    path = _model(tmp_path)
    _replace_member(path, "readme.txt", b"hello")
    with pytest.raises(ModelError, match="member 'readme.txt' is not a .npy array"):
        ShapeModel.load(path)
    path = tmp_path / "partial.npz"
    np.savez(path, format=np.array("omote-shape-model"), mean=np.zeros(3))
    with pytest.raises(ModelError, match="not an Omote shape model"):
        ShapeModel.load(path)


def test_a_fifo_as_a_model_is_refused_at_once(tmp_path):
    fifo = tmp_path / "model.npz"
    os.mkfifo(fifo)
    started = time.monotonic()
    with pytest.raises(ModelError, match="not a regular file"):
        ShapeModel.load(fifo)
    assert time.monotonic() - started < 1.0


def test_a_npy_file_header_is_checked_against_the_file(tmp_path):
    from core.npzfile import check_npy

    good = tmp_path / "shapes.npy"
    np.save(good, np.zeros((4, 5, 3), np.float32))
    assert check_npy(good, "shapes file") == ((4, 5, 3), np.float32)
    liar = tmp_path / "liar.npy"
    liar.write_bytes(_npy_header((10**13, 3)) + b"\0" * 100)
    with pytest.raises(OmoteError, match=r"liar.npy: unreadable shapes file \(its header declares "
                                         r"30,000,000,000,000 values of 8 bytes, the file holds 100 bytes\)"):
        check_npy(liar, "shapes file")


def test_a_garbled_npy_header_is_a_clear_error(tmp_path):
    """Found by the fuzzer: numpy's header parser raises tokenize.TokenError (not a ValueError) on an unclosed '['."""
    from core.npzfile import check_npy

    stream = io.BytesIO()
    np.save(stream, np.zeros((2, 3), np.float32))
    content = stream.getvalue().replace(b"}", b"[", 1)
    (tmp_path / "garbled.npy").write_bytes(content)
    with pytest.raises(OmoteError, match=r"garbled.npy: unreadable shapes file \((TokenError|SyntaxError|ValueError)"):
        check_npy(tmp_path / "garbled.npy", "shapes file")
    path = _model(tmp_path)
    _replace_member(path, "mean.npy", content)
    with pytest.raises(ModelError, match="unreadable model file"):
        ShapeModel.load(path)
