"""Shared test fixtures: small seeded databases in a tiny template, and paths to ../shared data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Every test gets its own user cache unless OMOTE_TEST_CACHE names a shared one (to reuse a generated demo)."""
    shared = os.environ.get("OMOTE_TEST_CACHE")
    monkeypatch.setenv("OMOTE_CACHE_DIR", shared or str(tmp_path_factory.mktemp("cache")))


def ict_dir() -> Path:
    return Path(os.environ.get("OMOTE_ICT_DIR", SHARED_DATA / "ict-facekit"))


def scans_dir() -> Path:
    return SHARED_DATA / "scans"


@pytest.fixture(scope="module")
def batch_template(tmp_path_factory):
    """A small batch folder (tests/core/batch_folders.py), made once per test module."""
    from tests.core.batch_folders import make_batch_folder

    return make_batch_folder(tmp_path_factory.mktemp("review") / "batch")


@pytest.fixture
def batch(batch_template, tmp_path):
    """A test's own copy of `batch_template` (review decisions write into its batch.sqlite)."""
    import shutil

    return shutil.copytree(batch_template, tmp_path / "batch")
