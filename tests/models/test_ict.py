"""ICT-FaceKit loader: counts, ranges, frame and size in mm, shapes, cache, bad input.

Known answers come from ../shared/data/ict-facekit/README.md and NOTES.md (measured there in cm).
"""

from __future__ import annotations

import os
import shutil
import tarfile

import numpy as np
import pytest

from facereg.errors import InputFileError
from facereg.mesh import FaceMesh
from facereg.models.ict import (EXTRA_EXPRESSIONS, FACS_TO_SHAPES, IBUG48_FROM_IBUG68,
                                PART_GROUPS, PART_POLYGON_RANGES, PART_VERTEX_RANGES, IctModel,
                                load_ict)
from facereg.models.ict import _read_cache
from facereg.paths import cache_dir, shared_dir

pytestmark = pytest.mark.shared_data


@pytest.fixture(scope="module")
def cache_root(tmp_path_factory):
    return tmp_path_factory.mktemp("ict-cache")


@pytest.fixture(scope="module")
def model(ict_archive, cache_root) -> IctModel:
    """A fresh parse of the archive (~5 s, once per module), cached into a temp folder."""
    return load_ict(ict_archive, cache_root=cache_root)


@pytest.fixture(scope="module")
def landmarks_mm(model):
    return model.neutral[model.landmark_vertices()]


def test_counts(model):
    assert model.neutral.shape == (26719, 3)
    assert model.faces.shape == (52220, 3) and model.face_uv.shape == (52220, 3)
    assert model.uv.shape == (28911, 2)
    assert model.polygons.shape == (26384, 4)
    assert (model.polygons[:, 3] == -1).sum() == 548          # the rest are quads
    assert model.identity_modes.shape == (100, 26719, 3)
    assert model.expression_count == 57 and model.expression_deltas.shape == (57, 26719, 3)
    assert len(model.config_expression_names) == 53
    assert model.expression_names[:2] == ("browDown_L", "browDown_R")
    assert model.expression_names[-4:] == EXTRA_EXPRESSIONS
    assert len(model.fitting_vertices) == 7801 and len(model.rigid_vertices) == 1487
    assert len(model.lap_rigid_vertices) == 18175
    assert model.rigid_landmarks.tolist() == [0, 36, 39, 42, 45, 16, 28, 31, 35]


def test_arrays_are_read_only(model):
    for name in ("neutral", "faces", "uv", "face_uv", "identity_modes", "expression_deltas"):
        with pytest.raises(ValueError):
            getattr(model, name)[0] = 0


def test_quads_match_triangles(model):
    quads = model.polygons[model.polygons[:, 3] >= 0]
    assert np.isin(quads, model.faces).all()
    first = np.searchsorted(model.face_polygon, np.arange(len(model.polygons)))
    assert np.array_equal(model.faces[first], model.polygons[:, :3])


def test_vertex_and_polygon_ranges_tile_the_mesh(model):
    top_level = [n for n in PART_VERTEX_RANGES if n not in ("narrow_face", "sclera_left", "iris_left",
                                                             "sclera_right", "iris_right")]
    for ranges, total in ((PART_VERTEX_RANGES, 26719), (PART_POLYGON_RANGES, 26384)):
        spans = sorted(ranges[n] for n in top_level)
        assert spans[0][0] == 0 and spans[-1][1] == total
        assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))
    assert PART_VERTEX_RANGES["face"] == (0, 9409)             # README [0:9408] inclusive
    assert PART_VERTEX_RANGES["teeth"] == (17039, 21451)
    assert model.part_face_mask(list(PART_VERTEX_RANGES)).all()


@pytest.mark.parametrize("part", ["face", "gums_tongue", "teeth", "eyeball_left", "iris_right",
                                  "lacrimal_left", "eye_occlusion_right", "eyelashes_left"])
def test_part_triangles_use_their_own_vertices(model, part):
    start, stop = PART_VERTEX_RANGES[part]
    used = model.part_vertex_index(part)
    assert used.min() >= start and used.max() < stop
    assert len(used) == stop - start


def test_head_polygons_share_face_border_vertices(model):
    used = model.part_vertex_index("head_neck")
    assert used.min() < PART_VERTEX_RANGES["face"][1]             # NOTES: from vertex 6548 upwards
    assert model.part_vertex_mask("skin").sum() == 11248


def test_unknown_part_is_rejected(model):
    with pytest.raises(ValueError, match="unknown ICT part 'nose'"):
        model.part_face_mask("nose")


def test_frame_and_size_in_mm(model, landmarks_mm):
    lm = landmarks_mm
    jaw_width = np.linalg.norm(lm[0] - lm[16])
    assert jaw_width == pytest.approx(147.3, abs=0.5)            # NOTES: 14.73 cm
    assert np.linalg.norm(lm[36] - lm[45]) == pytest.approx(89.2, abs=0.5)
    assert lm[45, 0] > 40 and lm[36, 0] < -40                    # +x is the subject's left
    assert lm[0, 0] == pytest.approx(-73.6, abs=0.1)
    assert lm[27, 1] > lm[30, 1] > lm[8, 1]                      # +y up: nasion, nose tip, chin
    face = model.neutral[:PART_VERTEX_RANGES["face"][1]]
    tip = face[np.argmax(face[:, 2])]
    assert abs(tip[0]) < 1e-6 and lm[30, 2] > face[:, 2].max() - 1.0   # nose tip: largest z
    extent = np.ptp(model.neutral, axis=0)
    assert extent == pytest.approx([248.32, 338.13, 223.20], abs=0.1)
    assert np.allclose(model.neutral[:, 0].max(), -model.neutral[:, 0].min())   # mirror-symmetric


def test_landmark_schemes(model, landmarks_mm):
    multipie = model.landmark_vertices()
    jaw3d = model.landmark_vertices(jawline="3d")
    assert len(multipie) == 68 and multipie[30] == 4857 and multipie[51] == 0
    changed = np.flatnonzero(multipie != jaw3d)
    assert set(changed) <= set(range(0, 8)) | set(range(9, 17))
    assert jaw3d[8] == multipie[8] == 966 and jaw3d[0] == 1278 and jaw3d[16] == 3496
    assert np.all(np.sign(model.neutral[jaw3d[:8], 0]) < 0)       # right jaw at -x
    ibug48 = model.landmark_vertices(scheme="ibug48")
    assert len(ibug48) == 48 and np.array_equal(ibug48, multipie[list(IBUG48_FROM_IBUG68)])
    assert IBUG48_FROM_IBUG68[:9] == (0, 2, 4, 6, 8, 10, 12, 14, 16)
    with pytest.raises(ValueError, match="jawline"):
        model.landmark_vertices(jawline="2d")


def test_zero_weights_give_the_neutral(model):
    assert np.array_equal(model.instance(), model.neutral)
    assert np.array_equal(model.instance(np.zeros(100), {"jawOpen": 0.0}), model.neutral)


def test_smile_moves_the_left_mouth_corner_only(model):
    lm = model.landmark_vertices()
    delta = model.instance(expression_weights={"mouthSmile_L": 1.0}) - model.neutral
    assert delta[lm[54]] == pytest.approx([7.06, 10.50, -9.06], abs=0.05)   # NOTES, x10
    assert np.all(delta[lm[48]] == 0)


def test_jaw_open_moves_the_chin_down(model):
    lm = model.landmark_vertices()
    half = model.instance(expression_weights={"jawOpen": 0.5}) - model.neutral
    full = model.instance(expression_weights={"jawOpen": 1.0}) - model.neutral
    assert full[lm[8], 1] < -20
    assert np.allclose(half, full / 2, atol=1e-9)               # linear in the weight


def test_weights_combine_linearly(model):
    rng = np.random.default_rng(7)
    w_id = model.random_identity_weights(rng)
    w_ex = {"eyeBlink_L": 0.7, "mouthSmile_R": 0.3}
    both = model.instance(w_id, w_ex)
    parts = (model.instance(w_id) - model.neutral) + (model.instance(expression_weights=w_ex) - model.neutral)
    assert np.allclose(both - model.neutral, parts, atol=1e-4)
    vector = model.expression_weight_vector(w_ex)
    assert np.allclose(model.instance(w_id, vector), both)
    config_order = vector[[model.expression_index(n) for n in model.config_expression_names]]
    assert np.allclose(model.instance(w_id, config_order), both)   # (53,) vectors accepted
    mean_shift = np.linalg.norm(both - model.instance(expression_weights=w_ex), axis=1).mean()
    assert 1.0 < mean_shift < 10.0                              # NOTES: 2.6-6.1 mm for N(0,1)


def test_bad_weights(model):
    with pytest.raises(ValueError, match="unknown ICT expression 'smile'"):
        model.instance(expression_weights={"smile": 1.0})
    with pytest.raises(ValueError, match="at most 100"):
        model.instance(np.zeros(101))
    with pytest.raises(ValueError, match="57 or 53"):
        model.instance(expression_weights=np.zeros(10))


def test_facs_table_names_model_shapes(model):
    assert FACS_TO_SHAPES["AU12"] == ("mouthSmile_L", "mouthSmile_R")
    assert FACS_TO_SHAPES["AU27"] == ("jawOpen",)
    assert len(FACS_TO_SHAPES) == 29
    for shapes in FACS_TO_SHAPES.values():
        for name in shapes:
            model.expression_index(name)


def test_instance_mesh_parts(model):
    full = model.instance_mesh()
    assert isinstance(full, FaceMesh) and full.faces.shape == (52220, 3) and full.uv.shape == (28911, 2)
    scan = model.instance_mesh(expression_weights={"jawOpen": 0.3}, parts="scan")
    kept = model.part_vertex_index("scan")
    assert np.array_equal(kept[:9409], np.arange(9409))         # landmark indices unchanged
    assert scan.vertex_count == len(kept) == 11248 + 2 * 1570
    assert np.allclose(scan.vertices, model.instance(expression_weights={"jawOpen": 0.3})[kept])
    assert scan.face_count == model.part_face_mask(PART_GROUPS["scan"]).sum()
    mask = model.part_face_mask("scan")
    assert np.array_equal(scan.uv[scan.face_uv], full.uv[full.face_uv][mask])   # per-corner UVs kept
    assert np.array_equal(kept[scan.faces], full.faces[mask])
    loose = model.instance_mesh(parts="teeth", compact=False)
    assert loose.vertex_count == 26719 and loose.faces.min() >= 17039


def test_cached_reload_equals_first_load(model, ict_archive, cache_root):
    folders = list((cache_root / "ict").iterdir())
    assert len(folders) == 1 and (folders[0] / "meta.json").is_file()
    assert not [p for p in folders[0].parent.iterdir() if p.name.startswith(".")]   # no temp left
    cached = load_ict(ict_archive, cache_root=cache_root)
    for name in ("neutral", "faces", "face_polygon", "polygons", "uv", "face_uv", "identity_modes",
                 "expression_deltas", "fitting_vertices", "rigid_vertices", "rigid_landmarks"):
        assert np.array_equal(getattr(cached, name), getattr(model, name)), name
        assert getattr(cached, name).dtype == getattr(model, name).dtype
    assert cached.expression_names == model.expression_names
    assert not cached.identity_modes.flags.writeable


def test_damaged_cache_is_ignored(model, tmp_path, cache_root):
    shutil.copytree(cache_root / "ict", tmp_path / "ict")
    folder = next((tmp_path / "ict").iterdir())
    assert _read_cache(folder) is not None
    (folder / "meta.json").write_text("{not json")
    assert _read_cache(folder) is None                         # so load_ict parses again
    (folder / "meta.json").write_text('{"format": 0}')
    assert _read_cache(folder) is None                         # old cache format


def test_missing_archive(tmp_path):
    missing = tmp_path / "FaceXModel.tar.xz"
    with pytest.raises(InputFileError, match="ICT-FaceKit model not found") as info:
        load_ict(missing, cache_root=tmp_path)
    assert str(info.value).startswith(str(missing))
    assert "\n" not in str(info.value)


def test_default_source_follows_facereg_shared(tmp_path, monkeypatch):
    monkeypatch.setenv("FACEREG_SHARED", str(tmp_path / "nowhere"))
    monkeypatch.setenv("FACEREG_CACHE", str(tmp_path / "c"))     # nor a copy fetched by `facereg data ict`
    assert shared_dir() == tmp_path / "nowhere" and cache_dir() == tmp_path / "c"
    with pytest.raises(InputFileError, match="FACEREG_SHARED.*facereg data ict"):
        load_ict(cache_root=tmp_path)


def test_folder_without_model(tmp_path):
    with pytest.raises(InputFileError, match="no FaceXModel/generic_neutral_mesh.obj"):
        load_ict(tmp_path, cache=False)


def test_truncated_archive(ict_tarball, tmp_path):
    truncated = tmp_path / "FaceXModel.tar.xz"
    truncated.write_bytes(ict_tarball.read_bytes()[:1_000_000])
    with pytest.raises(InputFileError, match="truncated"):
        load_ict(truncated, cache=False)


def test_not_an_archive(tmp_path):
    bogus = tmp_path / "model.tar.xz"
    bogus.write_bytes(b"v 0 0 0\n")
    with pytest.raises(InputFileError, match="not a tar archive"):
        load_ict(bogus, cache=False)


@pytest.mark.slow
def test_folder_source_equals_archive(model, ict_tarball, tmp_path):
    with tarfile.open(ict_tarball) as archive:
        archive.extractall(tmp_path, filter="data")
    clone = tmp_path        # a clone holds FaceXModel/; the FaceXModel folder itself works too
    from_folder = load_ict(clone, cache=False)
    assert np.array_equal(from_folder.neutral, model.neutral)
    assert np.array_equal(from_folder.expression_deltas, model.expression_deltas)
    assert np.array_equal(from_folder.faces, model.faces)
    os.remove(tmp_path / "FaceXModel" / "identity042.obj")
    with pytest.raises(InputFileError, match="identity042.obj"):
        load_ict(tmp_path / "FaceXModel", cache=False)
