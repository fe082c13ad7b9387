"""The correction page in a real browser: select a landmark, click the surface, it moves and is pinned."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

from facereg.io.landmarks import Landmarks
from facereg.paths import cache_dir
from facereg.viewer.server import CorrectionSession, serve
from helpers import grid_mesh

HERE = Path(__file__).parent


def _node_modules() -> Path:
    return Path(os.environ.get("FACEREG_NODE_DIR", cache_dir() / "node")) / "node_modules"


@pytest.mark.browser
def test_click_moves_and_pins_the_selected_landmark(tmp_path):
    chromium = os.environ.get("FACEREG_CHROMIUM", "/usr/bin/chromium")
    if shutil.which("node") is None or not Path(chromium).exists() or not (_node_modules() / "playwright-core").is_dir():
        pytest.skip("needs node, chromium and playwright-core: run tools/install_browser_deps.sh")
    mesh = grid_mesh(n=40)
    index = np.random.default_rng(1).choice(mesh.vertex_count, 48, replace=False)
    landmarks = Landmarks.from_scheme("facereg48", mesh.vertices[index], vertex_index=index)
    session = CorrectionSession(mesh, landmarks, out_path=tmp_path / "out.json")
    server = serve(session)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/"
        run = subprocess.run(["node", str(HERE / "browser" / "correct_page.cjs"), url, str(tmp_path / "page.png")],
                             capture_output=True, text=True, timeout=120,
                             env={**os.environ, "NODE_PATH": str(_node_modules())})
    finally:
        server.shutdown()
        server.server_close()
    payload = json.loads(run.stdout.strip().splitlines()[-1])
    assert payload.get("error") is None, payload
    assert payload["pinned"][30] and sum(payload["pinned"]) == 1
    moved = np.array(payload["positions"][30])
    # The clicked point is on the surface and away from where landmark 30 was.
    assert session.mesh.closest_points(moved[None]).distance_mm[0] < 1e-3
    assert np.linalg.norm(moved - landmarks.positions[30]) > 1.0
