"""The package's imports point only down the pipeline (import-linter's layers contract in pyproject.toml)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_imports_point_down_the_pipeline():
    executable = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    if executable is None:
        pytest.skip("import-linter is not installed (pip install -e '.[test]')")
    result = subprocess.run([executable, "--no-cache"], cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout[-3000:]


def test_test_module_names_are_unique():
    # pytest's default import mode needs unique basenames across test folders (no __init__.py).
    names = [p.name for p in (REPO / "tests").rglob("test_*.py")]
    duplicated = sorted({n for n in names if names.count(n) > 1})
    assert duplicated == []
