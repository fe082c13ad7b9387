"""Shared fixtures: paths to ../shared data (skipping with the reason when absent).

ICT-FaceKit and the .fap samples are found by :func:`facereg.paths.find_data`, as the library finds
them: in ../shared, else the copies `facereg data ict` / `facereg data fap-samples` fetched into the
cache (a fresh clone without ../shared); the skip reason names the command.
"""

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


def _need_data(name: str) -> Path:
    from facereg.paths import find_data, missing_data_hint

    found = find_data(name)
    if found is None:
        pytest.skip(missing_data_hint(name))
    return found


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    return _need(SHARED)


@pytest.fixture(scope="session")
def menpo_dir() -> Path:
    return _need(SHARED / "data" / "menpo3d-sample")


@pytest.fixture(scope="session")
def ict_archive() -> Path:
    """The ICT-FaceKit model for :func:`facereg.models.ict.load_ict`: ``FaceXModel.tar.xz`` from
    ../shared, or the fetched ``FaceXModel/`` files (a folder)."""
    return _need_data("ict")


@pytest.fixture(scope="session")
def ict_tarball() -> Path:
    """``FaceXModel.tar.xz`` itself (for tests of the archive reader; `facereg data ict` fetches the
    files, not the archive)."""
    found = _need_data("ict")
    if not found.is_file():
        pytest.skip(f"needs the archive FaceXModel.tar.xz (ICT-FaceKit in ../shared/data/ict-facekit); "
                    f"`facereg data ict` fetched the model's files into {found}, not the archive")
    return found


@pytest.fixture(scope="session")
def fap_dir() -> Path:
    """The MPEG-4 .fap samples folder (xface/, vreng/, greta/)."""
    return _need_data("fap-samples")


@pytest.fixture(autouse=True, scope="session")
def _cache_dir(tmp_path_factory):
    """Use the user's cache if set (so the ICT cache is reused), else a session temp folder."""
    if "FACEREG_CACHE" not in os.environ:
        default = Path.home() / ".cache" / "facereg"
        os.environ["FACEREG_CACHE"] = str(default)
    yield
