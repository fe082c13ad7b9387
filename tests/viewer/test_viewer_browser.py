"""The correction page in a real browser (headless Chromium driven by playwright-core).

One scripted review (tests/viewer/browser/review_session.cjs) walks through what a user does: N / P
through the landmarks, select (ring, centre, list), try to pick a hidden one, move one by clicking,
accept one, re-run, undo / redo, pan / reset / presets, close with unsaved changes, Quit with Save;
the tests below assert what the page reported and the file the server saved.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from facereg.io.landmarks import Landmarks, read_landmarks
from facereg.mesh import FaceMesh
from facereg.paths import cache_dir
from facereg.viewer.server import CorrectionSession, serve
from helpers import grid_mesh

HERE = Path(__file__).parent
PLATE_CENTRE = np.array([45.0, 0.0, 40.0])    # a plate hovering in front of landmark 0


def _node_modules() -> Path:
    return Path(os.environ.get("FACEREG_NODE_DIR", cache_dir() / "node")) / "node_modules"


def _browser_or_skip() -> None:
    chromium = os.environ.get("FACEREG_CHROMIUM", "/usr/bin/chromium")
    if shutil.which("node") is None or not Path(chromium).exists() or not (_node_modules() / "playwright-core").is_dir():
        pytest.skip("needs node, chromium and playwright-core: run tools/install_browser_deps.sh")


def run_page_script(server, script: str, *args: str, until_quit: bool = False) -> tuple[dict, bool]:
    """Serve `server` in a thread while ``node browser/SCRIPT URL ARGS`` drives the page; the script's
    last stdout line (JSON) and whether the server stopped by itself (the page's Quit) when
    `until_quit`. The report must carry no ``error``."""
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        run = subprocess.run(["node", str(HERE / "browser" / script), server.url, *args],
                             capture_output=True, text=True, timeout=300,
                             env={**os.environ, "NODE_PATH": str(_node_modules())})
        if until_quit:
            thread.join(timeout=10)
        stopped = not thread.is_alive()
    finally:
        if thread.is_alive():
            server.shutdown()
        server.server_close()
    lines = run.stdout.strip().splitlines()
    report = json.loads(lines[-1]) if lines else {"error": run.stderr[-2000:]}
    assert report.get("error") is None, report
    return report, stopped


def _scene() -> tuple[FaceMesh, Landmarks]:
    """A textured wavy 150 mm sheet plus a 30 mm plate 30 mm in front of it; 48 landmarks on the sheet,
    landmark 0 right behind the plate, the others away from it."""
    sheet = grid_mesh(n=40)
    s = np.linspace(-15, 15, 4)
    u, v = np.meshgrid(s, s)
    plate_vertices = np.stack([u.ravel(), v.ravel(), np.zeros(16)], axis=1) + PLATE_CENTRE
    quads = [(4 * r + c, 4 * r + c + 1, 4 * r + c + 5, 4 * r + c + 4) for r in range(3) for c in range(3)]
    plate_faces = np.array([f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))]) + sheet.vertex_count
    mesh = FaceMesh(np.concatenate([sheet.vertices, plate_vertices]), np.concatenate([sheet.faces, plate_faces]),
                    uv=sheet.uv, face_uv=np.concatenate([sheet.face_uv, np.zeros_like(plate_faces)]),
                    texture=sheet.texture, name="scene.obj")
    rng = np.random.default_rng(1)
    far = np.flatnonzero(np.linalg.norm(sheet.vertices[:, :2] - PLATE_CENTRE[:2], axis=1) > 40)
    index = np.concatenate([[np.argmin(np.linalg.norm(sheet.vertices[:, :2] - PLATE_CENTRE[:2], axis=1))],
                            rng.choice(far, 47, replace=False)])
    confidence = rng.uniform(0, 1, 48).round(3)
    confidence[[5, 6]] = confidence[7]          # ties are ordered by index
    landmarks = Landmarks.from_scheme("facereg48", sheet.vertices[index], vertex_index=index,
                                      extras={"confidence": confidence})
    return mesh, landmarks


@pytest.fixture(scope="module")
def review(tmp_path_factory):
    """(page report, saved landmarks, input landmarks, screenshot folder, whether the server stopped)."""
    _browser_or_skip()
    tmp = tmp_path_factory.mktemp("review")
    mesh, landmarks = _scene()

    def rematch(current):   # a stand-in matcher: every unpinned landmark moves 1 mm along x
        return replace(current, positions=np.where(current.pinned[:, None], current.positions,
                                                   current.positions + [1.0, 0, 0]))

    session = CorrectionSession(mesh, landmarks, out_path=tmp / "out.json", rematch=rematch)
    report, stopped = run_page_script(serve(session), "review_session.cjs", str(tmp), until_quit=True)
    saved = read_landmarks(tmp / "out.json") if (tmp / "out.json").exists() else None
    return report, saved, landmarks, tmp, stopped


def test_first_load_trades_the_token_for_a_cookie(review):
    report, *_ = review
    assert "token" not in report["address"] and report["address"].endswith("/")


def test_n_goes_through_every_landmark_by_ascending_confidence_and_p_steps_back(review):
    report, _, landmarks, _, _ = review
    confidence = landmarks.extras["confidence"]
    expected = sorted(range(48), key=lambda i: (confidence[i], i))
    assert report["n_order"] == expected
    assert report["after_p"] == expected[-2]


def test_selected_point_is_ringed_in_its_own_colour_centred_and_listed(review):
    report, _, _, shots, _ = review
    before = np.asarray(Image.open(shots / "before_select.png").convert("RGB")).astype(int)
    after = np.asarray(Image.open(shots / "selected.png").convert("RGB")).astype(int)
    box = report["canvas"]
    x0, y0, w, h = (int(round(box[k])) for k in ("x", "y", "width", "height"))
    region = (slice(y0, y0 + h), slice(x0, x0 + w))
    b, a = before[region], after[region]
    # The ring's magenta: strong red and blue, little green (confidence colours have blue 0.15,
    # pinned blue has red 0.3).
    ring = (np.abs(a - b).sum(axis=2) > 60) & (a[..., 0] > 200) & (a[..., 1] < 80) & (a[..., 2] > 170)
    assert ring.sum() > 40
    ys, xs = np.nonzero(ring)
    assert abs(xs.mean() - w / 2) < 4 and abs(ys.mean() - h / 2) < 4
    # Nothing magenta where the ring is not.
    assert not ((b[..., 0] > 200) & (b[..., 1] < 80) & (b[..., 2] > 170)).any()
    assert report["row_in_list"] is True, report["row_rect"]


def test_reference_picture_rings_the_selected_point_on_a_schematic_face(review):
    from facereg.schemes import SCHEMES, schematic_ibug68_mm

    report, _, landmarks, _, _ = review
    reference = report["reference"]
    assert reference["shown"] is True and reference["circles"] == 48
    ibug = SCHEMES["ibug68"].names.index(landmarks.names[report["selected_last"]])
    assert np.allclose(reference["selected_at"], schematic_ibug68_mm()[ibug], atol=0.05)


def test_hidden_landmark_is_reported_hidden_and_cannot_be_picked(review):
    report, *_ = review
    assert report["visible0"] is False
    assert report["selected_after_click_on_hidden"] == -1


def test_pan_reset_and_side_preset(review):
    report, *_ = review
    pan = report["pan"]
    assert np.linalg.norm(np.subtract(pan["after"], pan["home"])) > 5     # moved, not rotated
    assert pan["yaw"] == 0
    assert np.allclose(report["after_reset"], pan["home"])
    assert np.isclose(report["yaw_left"], -np.pi / 2)


def test_undo_redo_cover_rerun_and_accept(review):
    report, _, landmarks, _, _ = review
    rerun, undone = np.array(report["after_rerun"]), np.array(report["after_undo_rerun"])
    unpinned = [i for i in range(48) if i not in (10, 20, 30)]
    assert np.allclose(rerun[unpinned] - undone[unpinned], [1.0, 0, 0], atol=1e-3)
    assert np.allclose(undone[unpinned], landmarks.positions[unpinned], atol=1e-3)
    assert [i for i, p in enumerate(report["pinned_after_undo_redo"]) if p] == [10, 20, 30]


def test_dragging_the_selected_landmark_moves_it_along_the_surface(review):
    report, _, landmarks, _, _ = review
    dragged = np.array(report["position20_dragged"])
    assert report["drag_preview_shown"] is True and report["drag_rotated"] is False
    # It lands on the surface point under the cursor where the drag ended (to the pixel the mouse
    # event rounds to: ~0.2 mm here).
    assert np.linalg.norm(dragged - report["drag_target"]) < 0.5
    assert np.linalg.norm(dragged - landmarks.positions[20]) > 3.0


def test_view_toggles_names_wireframe_and_texture(review):
    report, *_ = review
    assert report["labels"] == report["visible_names"] and len(report["labels"]) > 40
    assert report["labels_off"] == 0
    wireframe, edges, indices, checked = report["wireframe"]
    assert wireframe is True and checked is True and edges == 2 * indices
    assert report["texture_off"] is False and report["texture_back"] is True


def test_close_with_unsaved_changes_asks_first(review):
    report, *_ = review
    assert report["dirty_before_close"] is True
    assert report["close_cancelled"] is True
    assert report["close_cancelled_after_quit"] is False     # saved and stopped: nothing to lose


def test_quit_saves_and_stops_the_server_and_the_file_holds_every_edit(review):
    report, saved, landmarks, _, stopped = review
    assert report["quit_dialog_shown"] is True
    assert stopped and report["stopped"]["saved"].endswith("out.json")
    assert saved is not None
    assert np.flatnonzero(saved.pinned).tolist() == [10, 20, 30]
    # 30 moved by the click onto the surface, 10 accepted where it was, the re-run undone for the rest.
    moved = saved.positions[30]
    assert np.linalg.norm(moved - landmarks.positions[30]) > 1.0
    assert np.allclose(moved, report["position30_moved"], atol=1e-3)
    assert np.allclose(saved.positions[10], landmarks.positions[10], atol=1e-3)
    assert np.allclose(saved.positions[20], report["position20_dragged"], atol=1e-3)
    rest = [i for i in range(48) if i not in (10, 20, 30)]
    assert np.allclose(saved.positions[rest], landmarks.positions[rest], atol=1e-3)
    mesh, _ = _scene()
    assert mesh.closest_points(moved[None]).distance_mm[0] < 1e-3


def test_marking_from_scratch_follows_the_prompts_and_saves_every_point(tmp_path):
    _browser_or_skip()
    mesh = grid_mesh(n=40)
    names = ("nose_tip", "chin", "left_eye", "right_eye", "mouth")
    landmarks = Landmarks("custom", names, np.full((5, 3), np.nan))
    session = CorrectionSession(mesh, landmarks, out_path=tmp_path / "marked.pp", mode="mark")
    report, _ = run_page_script(serve(session), "mark_session.cjs")
    assert report["selected"] == [0, 1, 2, 3, 4]
    assert report["prompts"][0] == "Place 1 of 5: nose_tip — click where it goes on the surface"
    assert report["prompts"][3] == "Place 4 of 5: right_eye — click where it goes on the surface"
    assert report["after_all"] == f"All 5 points placed: Save writes {tmp_path / 'marked.pp'}"
    assert report["save_buttons_hidden"] == [True, True, True]
    assert report["prompt_again"] == "Place 5 of 5: mouth — click where it goes on the surface"
    assert report["dirty"] is False
    saved = read_landmarks(tmp_path / "marked.pp", unit="mm")
    assert saved.names == names and not saved.pinned.any()
    p = saved.positions
    assert mesh.closest_points(p).distance_mm.max() < 1e-3                  # on the surface
    # Where they were clicked: screen right is +x, screen up is +y (front view).
    assert p[0, 0] < p[2, 0] < p[1, 0] and p[0, 1] > p[2, 1] > p[3, 1]
    assert abs(p[0, 1] - p[1, 1]) < 1.0
    # The last one was placed again after the undo, at the second click (60 px right, 100 down).
    assert p[2, 0] < p[4, 0] < p[1, 0] and p[4, 1] < p[3, 1]


def test_marking_adds_reorders_deletes_and_renames_points(tmp_path):
    _browser_or_skip()
    mesh = grid_mesh(n=40)
    session = CorrectionSession(mesh, Landmarks("custom", ("a", "b", "c"), np.full((3, 3), np.nan)),
                                out_path=tmp_path / "marked.json", mode="mark")
    report, _ = run_page_script(serve(session), "mark_edit.cjs")
    assert report["edit_controls_shown"] is True
    # Names after each step, and the selection following the edited point.
    assert report["steps"] == [["a,top,b,c", 1], ["a,b,top,c", 2], ["a,b,top", -1], ["a,bee,top", 1]]
    saved = read_landmarks(tmp_path / "marked.json")
    assert saved.names == ("a", "bee", "top")
    assert mesh.closest_points(saved.positions).distance_mm.max() < 1e-3
    assert saved.positions[0, 0] < saved.positions[1, 0] < saved.positions[2, 0]      # clicked left to right
