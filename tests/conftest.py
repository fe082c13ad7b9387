"""Shared fixtures: paths to ../shared data (skipping with the reason when absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEREG_SHARED", REPO.parent / "shared"))


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"needs {path}: see ../shared/README.md")
    return path


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _need(SHARED)


@pytest.fixture(scope="session")
def menpo_dir() -> Path:
    return _need(SHARED / "data" / "menpo3d-sample")


@pytest.fixture(scope="session")
def ict_archive() -> Path:
    return _need(SHARED / "data" / "ict-facekit" / "FaceXModel.tar.xz")


@pytest.fixture(scope="session")
def fap_dir() -> Path:
    return _need(SHARED / "data" / "mpeg4-fap-samples")


@pytest.fixture(autouse=True, scope="session")
def _cache_dir(tmp_path_factory):
    """Use the user's cache if set (so the ICT cache is reused), else a session temp folder."""
    if "FACEREG_CACHE" not in os.environ:
        default = Path.home() / ".cache" / "facereg"
        os.environ["FACEREG_CACHE"] = str(default)
    yield
