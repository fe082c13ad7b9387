"""A GLB written by `facereg animate`: valid for the Khronos validator, and played by three.js in Chromium.

Reuses the node harness of tests/export/browser (run_three.cjs, morph_page.html, validate.cjs) and
the skip logic of tests/export/test_gltf.py (skips with the reason when node, the npm packages or
chromium are missing).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from facereg.cli import app
from facereg.geometry import transform_points


def _load_export_harness():
    path = Path(__file__).resolve().parents[1] / "export" / "test_gltf.py"
    spec = importlib.util.spec_from_file_location("_facereg_export_browser_harness", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


harness = _load_export_harness()
http_root = harness.http_root     # fixture: (base URL, served folder); skips without node/chromium

SEQUENCE = ["neutral", "joy", "neutral", "surprise", "joy"]


def _animate_glb(folder: Path, sphere, helpers) -> tuple[Path, list[str]]:
    """Register a small textured dataset and run `facereg animate` on it; returns the GLB path."""
    vertices, faces = sphere
    rng = np.random.default_rng(4)
    scans = {"neutral": vertices,
             "joy": transform_points(vertices + helpers.bump(vertices, (0, -80, 0), 50.0, (0, 3, 8)), helpers.pose(rng)),
             "surprise": transform_points(vertices + helpers.bump(vertices, (0, 0, 80), 40.0, (0, 6, 2)),
                                          helpers.pose(rng))}
    root = helpers.registered(folder / "reg", faces, {"p1": scans}, textured=True)
    out = folder / "p1.glb"
    run = CliRunner().invoke(app, ["animate", "p1", "-o", str(out), "--dataset", str(root), "--sequence",
                                   ",".join(SEQUENCE), "--fps", "20", "--hold", "0.3", "--transition", "0.4"])
    assert run.exit_code == 0, run.output
    return out, ["joy", "surprise"]


def test_animate_glb_passes_the_khronos_validator(sphere, helpers, tmp_path):
    path, _ = _animate_glb(tmp_path, sphere, helpers)
    report = harness.validate(path)
    assert report["errors"] == 0, report["messages"]
    assert report["warnings"] == 0, report["messages"]
    assert report["info"]["hasMorphTargets"] is True and report["info"]["animationCount"] == 1


@pytest.mark.browser
def test_threejs_plays_the_animate_glb(sphere, helpers, http_root):
    base_url, folder = http_root
    path, names = _animate_glb(folder, sphere, helpers)
    seconds = 5 * 0.3 + 4 * 0.4
    url = f"{base_url}/harness/morph_page.html?glb=/data/{path.name}&seconds={seconds:.2f}"
    result = harness._node("run_three.cjs", url, str(harness.CHROMIUM))[0]
    assert result["ok"], result["errors"] + result["console"]
    assert result["morphTargetCount"] == len(names) == result["morphAttributeCount"]
    assert result["morphTargetNames"] == names
    assert result["animationCount"] == 1 and result["hasTexture"]
    assert abs(result["clipDuration"] - seconds) < 1e-3
    weights = np.array([s["weights"] for s in result["samples"]])
    assert len(weights) >= 5
    # Over the clip every target is reached and released: its weight changes over time.
    assert np.ptp(weights[:, 0]) > 0.5 and np.ptp(weights[:, 1]) > 0.5, weights
    # The weights the mixer reports follow the keyframes the file stores.
    from facereg.export import read_glb_morphs

    stored = read_glb_morphs(path)
    played = np.array([s["time"] for s in result["samples"]])
    expected = np.column_stack([np.interp(played, stored.times_s, stored.weights[:, j]) for j in range(len(names))])
    assert np.allclose(weights, expected, atol=1e-3)
