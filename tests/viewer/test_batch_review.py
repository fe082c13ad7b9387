"""Batch review (`facereg correct --batch DIR`): scans worst first, Save and next, then stop."""

from __future__ import annotations


import numpy as np
import pytest

from facereg.io import save_mesh
from facereg.io.landmarks import Landmarks, read_landmarks, write_landmarks
from facereg.viewer.batch import Batch, find_batch_items
from facereg.viewer.server import serve
from facereg.viewer.session import open_session
from helpers import grid_mesh
from test_viewer_browser import _browser_or_skip, run_page_script


def _folder(tmp_path):
    """Three scans: b (mean confidence 0.2), a (0.6), c (no confidence, a .pp file)."""
    folder = tmp_path / "scans"
    (folder / "sub").mkdir(parents=True)
    mesh = grid_mesh(n=20)
    rng = np.random.default_rng(0)
    for path, confidence in ((folder / "a.obj", 0.6), (folder / "sub" / "b.obj", 0.2), (folder / "c.obj", None)):
        save_mesh(path, mesh)
        index = rng.choice(mesh.vertex_count, 5, replace=False)
        extras = {} if confidence is None else {"confidence": np.full(5, confidence)}
        landmarks = Landmarks("custom", tuple("vwxyz"), mesh.vertices[index], vertex_index=index, extras=extras)
        write_landmarks(path.with_suffix(".pp" if confidence is None else ".landmarks.json"), landmarks)
    (folder / "lonely.obj").write_bytes((folder / "a.obj").read_bytes())    # no landmarks: not in the batch
    return folder


def test_items_are_paired_and_ordered_worst_first(tmp_path):
    folder = _folder(tmp_path)
    items = find_batch_items(folder)
    assert [item.mesh_path.name for item in items] == ["b.obj", "a.obj", "c.obj"]
    assert [item.out_path.name for item in items] == ["b.corrected.json", "a.corrected.json", "c.corrected.json"]
    assert items[0].out_path.parent == folder / "sub"
    assert np.isclose(items[0].mean_confidence, 0.2) and np.isnan(items[2].mean_confidence)


def test_an_empty_folder_is_a_one_line_error(tmp_path):
    from facereg.errors import InputFileError

    with pytest.raises(InputFileError, match="no scan with a landmark file beside it"):
        find_batch_items(tmp_path)


def test_save_and_next_in_the_browser_goes_through_every_scan_then_stops(tmp_path):
    _browser_or_skip()
    folder = _folder(tmp_path)
    items = find_batch_items(folder)
    batch = Batch(items, lambda item: open_session(item.mesh_path, item.landmarks_path, out_path=item.out_path,
                                                   unit="mm"))
    report, stopped = run_page_script(serve(batch.first(), batch=batch), "batch_session.cjs", until_quit=True)
    assert report["titles"] == ["b.obj (scan 1 of 3, worst first)", "a.obj (scan 2 of 3, worst first)",
                                "c.obj (scan 3 of 3, worst first)"]
    assert report["last"].startswith(f"Saved {items[2].out_path}. That was the last scan")
    assert stopped
    for k, item in enumerate(items):
        saved = read_landmarks(item.out_path)
        # On each scan landmark k was accepted (pinned where it was) before Save and next.
        assert np.flatnonzero(saved.pinned).tolist() == [k]
        original = read_landmarks(item.landmarks_path, unit="mm")
        assert np.allclose(saved.positions, original.positions, atol=1e-3)
