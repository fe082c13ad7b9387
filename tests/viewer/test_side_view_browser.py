"""The side view in a real browser: the model beside the scan (linked cameras, the corresponding
model point ringed) and a registered mesh's morph preview, plus the controls the review script does
not press. Procedural faces (facereg.viewer.demo_scene): no data from ../shared."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from facereg.io.landmarks import read_landmarks
from facereg.viewer.demo_scene import demo_scene
from facereg.viewer.server import CorrectionSession, serve
from test_viewer_browser import _browser_or_skip, run_page_script

MAGENTA = (200, 80, 170)     # the selection ring: R > 200, G < 80, B > 170 (no confidence colour is)


@pytest.fixture(scope="module")
def side(tmp_path_factory):
    _browser_or_skip()
    tmp = tmp_path_factory.mktemp("side")
    scan, landmarks, model, model_landmarks, preview = demo_scene(n=70)
    session = CorrectionSession(scan, landmarks, out_path=tmp / "out.json", model=(model, model_landmarks),
                                preview=preview, preview_name="scan.glb")
    report, stopped = run_page_script(serve(session), "side_view.cjs", str(tmp), until_quit=True)
    report["server_stopped"] = stopped
    return report, tmp, session, preview


def _crop(path, box):
    image = np.asarray(Image.open(path).convert("RGB")).astype(int)
    x0, y0, w, h = (int(round(box[k])) for k in ("x", "y", "width", "height"))
    return image[y0:y0 + h, x0:x0 + w]


def _magenta(a):
    return (a[..., 0] > MAGENTA[0]) & (a[..., 1] < MAGENTA[1]) & (a[..., 2] > MAGENTA[2])


def test_side_view_offers_the_model_and_the_preview(side):
    report, *_ = side
    assert report["side_kinds"] == ["model", "preview"] and report["shown"] == "model"
    assert report["boxes"]["side"]["x"] + report["boxes"]["side"]["width"] <= report["boxes"]["main"]["x"] + 1


def test_linked_cameras_rotate_and_zoom_both_views_together(side):
    report, shots, _, _ = side
    start, after_side, after_main = report["linked_start"], report["after_side_drag"], report["after_main_drag"]
    assert start["main"] == start["side"]
    # Dragging the side view turned the main camera, and it stayed equal to the side one.
    assert abs(after_side["main"][0] - start["main"][0]) > 0.3 and abs(after_side["main"][1] - start["main"][1]) > 0.1
    assert np.allclose(after_side["main"], after_side["side"])
    assert abs(after_main["side"][0] - after_side["side"][0]) > 0.3 and np.allclose(after_main["main"], after_main["side"])
    wheel = report["after_side_wheel"]
    assert wheel["main"][2] > after_main["main"][2] * 1.2 and np.allclose(wheel["main"], wheel["side"])
    # And the main view's pixels changed with the side view's drag.
    main = report["boxes"]["main"]
    before, after = _crop(shots / "linked_before.png", main), _crop(shots / "linked_after_side_drag.png", main)
    assert (np.abs(before - after).sum(axis=2) > 60).mean() > 0.05


def test_unlinked_side_view_turns_alone_and_relinking_takes_the_main_camera(side):
    report, *_ = side
    assert report["unlinked_checkbox"] is False
    before, after = report["after_side_wheel"], report["after_unlinked_side_drag"]
    assert after["main"] == before["main"]
    assert abs(after["side"][0] - before["side"][0]) > 0.5
    # Unlinked, selecting a landmark centres the model view on the model's point of that name.
    centre, point, model_name, name = report["unlinked_select"]
    assert model_name == name and np.allclose(centre, point)
    assert report["relinked_checkbox"] is True and report["relinked"]["side"] == report["relinked"]["main"]


def test_the_selected_landmarks_model_point_is_ringed_in_the_model_view(side):
    report, shots, session, _ = side
    assert report["highlighted_name"] == report["selected_name"] == session.landmarks.names[30]
    assert report["highlighted_none"] == -1
    box = report["boxes"]["side"]
    ringed, plain = _crop(shots / "model_highlight.png", box), _crop(shots / "model_no_highlight.png", box)
    ring = _magenta(ringed) & ~_magenta(plain)
    assert ring.sum() > 40 and not _magenta(plain).any()
    ys, xs = np.nonzero(ring)
    x, y = report["highlighted_screen"]
    assert abs(xs.mean() + box["x"] - x) < 3 and abs(ys.mean() + box["y"] - y) < 3
    assert report["side_labels"] > 30          # the model's names in 3-D too (G)


def test_model_is_fitted_onto_the_scan_by_its_landmarks(side):
    _, _, session, _ = side
    header = session.side_view("model")[0]
    scan, truth, model, model_landmarks, _ = demo_scene(n=70)
    fitted = np.array(header["landmark_positions"])
    # Another face (wider, deeper), turned 15 degrees and 40 mm away: after the fit the model's points
    # sit within a few mm of the scan's true ones; unfitted they would be tens of mm off.
    assert np.sqrt(((fitted - truth.positions) ** 2).sum(axis=1).mean()) < 5.0
    assert np.sqrt(((model_landmarks.positions - truth.positions) ** 2).sum(axis=1).mean()) > 30.0
    assert header["fit"]["shared_names"] == 68


def test_morph_slider_changes_the_rendered_mesh_by_the_target(side):
    report, shots, _, preview = side
    kind, panel_shown, targets = report["preview_shown"]
    assert kind == "preview" and panel_shown and targets == ["smile"]
    assert report["weight"] == [1, "1.00"] and report["weight_after_reset"] == 0
    sample = np.array(report["morphed_sample"])
    index = sample[:, 0].astype(int)
    expected = preview.vertices[index] + preview.displacements[0][index]
    assert np.abs(sample[:, 1:] - expected).max() < 1e-3
    assert np.abs(preview.displacements[0][index]).max() > 3.0         # the sample includes the mouth
    box = report["morph_box"]
    a, b = _crop(shots / "morph_0.png", box), _crop(shots / "morph_1.png", box)
    changed = np.abs(a - b).sum(axis=2) > 40
    assert changed.mean() > 0.01
    ys, xs = np.nonzero(changed)          # around the mouth (centred in both views, linked)
    assert abs(xs.mean() - box["width"] / 2) < box["width"] / 4


def test_presets_wheel_and_home(side):
    report, *_ = side
    assert np.isclose(report["yaw_r"], np.pi / 2) and np.isclose(report["yaw_l"], -np.pi / 2) and report["yaw_f"] == 0
    assert report["zoom"][1] < report["zoom"][0] * 0.9
    yaw, pitch, distance, *offset = report["after_home"]
    assert yaw == 0 and pitch == 0 and np.isclose(distance, 4.2) and np.allclose(offset, 0)


def test_accept_unpin_undo_ctrl_y_and_the_save_button(side):
    report, shots, session, _ = side
    assert report["dirty_before_save"] is True and report["pinned"] == [5]
    assert report["status_after_save"] == f"Saved {shots / 'out.json'}"
    saved = read_landmarks(shots / "out.json")
    assert np.flatnonzero(saved.pinned).tolist() == [5]
    assert np.allclose(saved.positions, session.landmarks.positions, atol=1e-3)


def test_buttons_and_boxes_do_what_their_keys_do(side):
    report, *_ = side
    assert np.isclose(report["yaw_right_button"], np.pi / 2)
    assert report["wireframe_box"] == [True, True, True]          # both views
    shown, labels, visible = report["labels_box"]
    assert shown is True and labels == visible > 10          # the right side view: one half of the face
    assert report["morph_target"] == "0"


def test_quit_cancel_keeps_serving_and_quit_without_saving_keeps_the_saved_file(side):
    report, shots, session, _ = side
    assert report["quit_dialog"] is True and report["after_cancel"] is True and report["still_serving"] is True
    assert report["stopped"] == {"stopped": True, "saved": None, "dirty": True} and report["server_stopped"]
    # Landmark 7 was accepted after the save: the session holds it, the file does not.
    assert session.landmarks.pinned[7]
    assert np.flatnonzero(read_landmarks(shots / "out.json").pinned).tolist() == [5]
