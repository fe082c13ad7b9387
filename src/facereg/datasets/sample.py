"""The menpo3d sample: a real textured scan (james) and a mean-face template, with landmarks.

``fetch_sample()`` makes the files available in ``<cache>/menpo3d-sample``: copied from
``../shared/data/menpo3d-sample`` when that exists, otherwise taken from the menpo3d 0.8.6 source
package on PyPI (``pip download --no-deps --no-build-isolation menpo3d==0.8.6``; numpy and wheel
must be installed, since pip prepares the sdist's metadata). BSD-3 licence, (c) Imperial College
London and others: the licence files are copied along.

The template (``template.ply``) is in micrometres and its vertex colours are a false-colour map,
not skin: :func:`load_sample` marks them so, and appearance steps ignore them.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path
from typing import NamedTuple

from facereg.errors import DatasetError
from facereg.io import load_mesh
from facereg.io.landmarks import Landmarks, read_landmarks
from facereg.mesh import FaceMesh
from facereg.paths import cache_dir, shared_dir

SAMPLE_FILES = ("james.obj", "james.obj.mtl", "james.jpg", "james.ljson", "template.ply",
                "template.ljson")
LICENCE_FILES = ("LICENSE.txt", "AUTHORS.txt")
MENPO3D_VERSION = "0.8.6"


class Sample(NamedTuple):
    james: FaceMesh                 # real textured scan, mm
    james_landmarks: Landmarks      # iBUG-68 (reordered from the file's own order)
    template: FaceMesh              # mean face, loaded from micrometres to mm; false colours
    template_landmarks: Landmarks   # iBUG-68
    folder: Path


def sample_dir() -> Path:
    return cache_dir() / "menpo3d-sample"


def _complete(folder: Path) -> bool:
    return all((folder / name).is_file() for name in SAMPLE_FILES)


def _from_pypi(destination: Path) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        command = [sys.executable, "-m", "pip", "download", "--no-deps", "--no-build-isolation",
                   "-d", tmp, f"menpo3d=={MENPO3D_VERSION}"]
        result = subprocess.run(command, capture_output=True, text=True)
        archives = list(Path(tmp).glob("menpo3d-*.tar.gz"))
        if result.returncode != 0 or not archives:
            output = (result.stderr or "") + (result.stdout or "")
            if "bdist_wheel" in output:
                raise DatasetError("pip needs the 'wheel' package (and numpy) to prepare the menpo3d "
                                   f"{MENPO3D_VERSION} source package: pip install wheel numpy, then try again")
            errors = [line.strip() for line in output.splitlines() if "error" in line.lower()] or ["no output"]
            raise DatasetError(f"could not download menpo3d=={MENPO3D_VERSION} from PyPI ({errors[0]}); "
                               "check the network or set FACEREG_SHARED to a folder with "
                               "data/menpo3d-sample")
        with tarfile.open(archives[0]) as archive:
            for member in archive.getmembers():
                name = Path(member.name).name
                parts = Path(member.name).parts
                wanted = (name in SAMPLE_FILES and "data" in parts) or (name in LICENCE_FILES and len(parts) == 2)
                if member.isfile() and wanted:
                    (destination / name).write_bytes(archive.extractfile(member).read())


def fetch_sample(*, force: bool = False) -> Path:
    """Make the menpo3d sample available in the cache and return its folder."""
    folder = sample_dir()
    if _complete(folder) and not force:
        return folder
    staging = Path(tempfile.mkdtemp(prefix=".menpo3d-sample.", dir=_ensure(folder.parent)))
    try:
        source = shared_dir() / "data" / "menpo3d-sample"
        if _complete(source):
            for name in SAMPLE_FILES + LICENCE_FILES:
                if (source / name).is_file():
                    shutil.copyfile(source / name, staging / name)
        else:
            _from_pypi(staging)
        if not _complete(staging):
            raise DatasetError(f"the menpo3d sample is incomplete (need {', '.join(SAMPLE_FILES)})",
                               path=source)
        if folder.exists():
            shutil.rmtree(folder)
        staging.rename(folder)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return folder


def _ensure(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def load_sample() -> Sample:
    """Fetch (if needed) and load the sample; the template's colours are flagged as false colour."""
    folder = fetch_sample()
    james = load_mesh(folder / "james.obj", unit="mm")
    template = load_mesh(folder / "template.ply", unit="um", false_colour=True)
    return Sample(james, read_landmarks(folder / "james.ljson", unit="mm"), template,
                  read_landmarks(folder / "template.ljson", unit="um"), folder)
