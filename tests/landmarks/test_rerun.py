"""Re-running the matching around a pinned point (the correction tool's "Re-run matching"): an
unpinned landmark moves only where the re-run's own cost says the new position is better."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from facereg.landmarks.match import keep_better, match_landmarks, score_landmarks

sys.path.insert(0, str(Path(__file__).parent))
from synthetic import ict_face, pose_matrix  # noqa: E402

PIN = 51   # the upper lip's middle, as in the james report of issue #14
# A pin whose re-run also moves points to where they score worse (to be put back): with the jaw
# contour carried by the field's stiff stage (match's ``contour_stage``) pin 51's re-run moves
# none such on this pair (8 changed, 8 kept); the inner lip's 61 moves 20, 11 kept.
PIN_PUT_BACK = 61


@pytest.fixture(scope="module")
def pair():
    model = ict_face(5)
    scan, truth = ict_face(2, "joy", pose=pose_matrix(15.0, 5.0, 0.0))
    first = match_landmarks(*model, scan).landmarks
    return model, scan, truth, first


def _pin_truth(first, truth, pin=PIN):
    positions, pinned = first.positions.copy(), first.pinned.copy()
    positions[pin], pinned[pin] = truth.positions[pin], True
    return replace(first, positions=positions, pinned=pinned)


def test_scoring_reproduces_the_runs_own_cost(pair):
    model, scan, _, first = pair
    result = match_landmarks(*model, scan)
    score = score_landmarks(result, result.landmarks.positions)
    # the refinement's last sweep scores a landmark before its later neighbours moved: ~1e-2 at most
    assert np.median(np.abs(score - result.landmarks.extras["cost"])) < 1e-9
    assert np.abs(score - result.landmarks.extras["cost"]).max() < 0.05


def test_rerun_moves_a_point_only_where_its_new_position_scores_lower(pair):
    model, scan, truth, first = pair
    current = _pin_truth(first, truth, PIN_PUT_BACK)
    result = match_landmarks(*model, scan, pinned=current.subset([current.names[PIN_PUT_BACK]]))
    merged = keep_better(result, current.positions, movable=~current.pinned)
    moved = merged.moved
    changed = (result.landmarks.positions != current.positions).any(axis=1) & ~current.pinned
    assert moved.any() and changed.sum() > moved.sum()   # some changed points are put back
    # Each moved point scores lower where it went than where it was, its neighbours where they ended.
    final = merged.positions
    here = score_landmarks(result, final, context=final)
    back = score_landmarks(result, np.where(moved[:, None], current.positions, final), context=final)
    assert (here[moved] < back[moved]).all()
    # Everything else is exactly where it was; the pin too.
    assert np.array_equal(final[~moved], current.positions[~moved])
    assert np.array_equal(final[PIN_PUT_BACK], truth.positions[PIN_PUT_BACK])


def test_correction_session_rerun_keeps_unimproved_points_bit_identical(pair, tmp_path):
    from facereg.viewer.server import CorrectionSession
    from facereg.viewer.session import rematch_function

    model, scan, truth, first = pair
    session = CorrectionSession(scan, first, out_path=tmp_path / "out.json", rematch=rematch_function(*model, scan))
    session.move(PIN, truth.positions[PIN])
    before = session.landmarks
    payload = session.rematch()
    after = session.landmarks
    moved = (after.positions != before.positions).any(axis=1)
    assert not moved[PIN] and after.pinned[PIN] and after.pinned.sum() == 1
    assert payload["rematch"]["by_cost"] and payload["rematch"]["moved"] == moved.sum() > 0
    assert np.array_equal(after.vertex_index[~moved], before.vertex_index[~moved])
    assert "previous_cost" not in after.extras
    # The stale costs of the first run (other pins) no longer decide: moved points are cheaper
    # where they went than where they were, under the re-run's cost.
    result = match_landmarks(*model, scan, pinned=before.subset([before.names[PIN]]))
    here = score_landmarks(result, after.positions)
    back = score_landmarks(result, np.where(moved[:, None], before.positions, after.positions),
                           context=after.positions)
    assert (here[moved] < back[moved]).all()
