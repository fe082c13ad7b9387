"""Mesh quality of registrations: fold-over repair, the closed lip seam, unit normals over holes,
the mouth bag and the quality figures."""

from __future__ import annotations

import numpy as np
import pytest

from facereg import geometry
from facereg.export.gltf import unit_normals
from facereg.export.interior import with_interior
from facereg.mesh import FaceMesh
from facereg.registration import OUTSIDE, register
from facereg.registration.interior import mouth_bag
from facereg.registration.mouth import lip_seam_paths, seam_gaps
from facereg.registration.quality import base_fold_mask, local_flip_mask, mesh_quality, normal_jump_count


@pytest.fixture(scope="module")
def james(menpo_dir):
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks

    return (load_mesh(menpo_dir / "james.obj", unit="mm", load_texture=False),
            read_landmarks(menpo_dir / "james.ljson", unit="mm"))


def flat_grid(side: int):
    """A flat `side` x `side` grid at 1 mm (z = 0): vertices (n, 3), triangles (m, 3) facing +z (split
    along the +x+y diagonal) and the (side, side) vertex index."""
    x, y = np.meshgrid(np.arange(side, dtype=float), np.arange(side, dtype=float))
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(side * side)], axis=1)
    index = np.arange(side * side).reshape(side, side)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    return vertices, np.vstack([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]), index


def with_holes(mesh: FaceMesh, landmarks, *, cheek_mm: float = 6.0) -> FaceMesh:
    """`mesh` without its triangles within 9 mm of the eye centres and `cheek_mm` of a cheek point."""
    names = list(landmarks.names)
    centres = [landmarks.positions[[names.index(f"eye_{side}_{i}") for i in range(6)]].mean(axis=0)
               for side in ("right", "left")]
    cheek = 0.5 * (landmarks.positions[names.index("jaw_03")] + landmarks.positions[names.index("nose_base_0")])
    cheek = mesh.closest_points(cheek[None]).points[0]   # the chord's midpoint lies inside the head
    centroid = mesh.vertices[mesh.faces].mean(axis=1)
    keep = np.ones(len(mesh.faces), dtype=bool)
    for point, radius in ((centres[0], 9.0), (centres[1], 9.0), (cheek, cheek_mm)):
        keep &= np.linalg.norm(centroid - point, axis=1) > radius
    return FaceMesh(mesh.vertices, mesh.faces[keep])


def test_closed_mouth_registration_has_no_lip_opening_wider_than_half_a_millimetre(james):
    mesh, landmarks = james
    registration = register(mesh, landmarks, base="ibug68", levels=4)
    paths = lip_seam_paths(registration.base, registration.faces)
    assert paths is not None and len(paths[0]) == 2 * 16 + 1   # lip_inner_1..3 and 7..5 at level 4
    assert seam_gaps(registration.vertices, paths).max() <= 0.5


def test_closed_mouth_with_template_landmarks_matched_onto_it_has_no_lip_opening(james, menpo_dir):
    """The demo path: the template's landmarks matched onto james put his inner lip landmarks 4.6 mm
    apart on a closed mouth; the scan (its lip surface continuous between the lips, a shallow crease)
    decides that the lips touch, so no slit shows (4.6 mm before the scan was asked)."""
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks
    from facereg.landmarks.match import match_landmarks

    mesh, _ = james
    template = load_mesh(menpo_dir / "template.ply", unit="um", load_texture=False)
    matched = match_landmarks(template, read_landmarks(menpo_dir / "template.ljson", unit="um"), mesh).landmarks
    registration = register(mesh, matched, base="ibug68", levels=4)
    paths = lip_seam_paths(registration.base, registration.faces)
    names = list(matched.names)
    assert np.linalg.norm(matched.positions[names.index("lip_inner_2")]
                          - matched.positions[names.index("lip_inner_6")]) > 3.0   # the case, not a closed pair
    assert seam_gaps(registration.vertices, paths).max() <= 0.5
    assert registration.fold_count <= 5


@pytest.mark.parametrize("name", ["template", "james"])
def test_closed_mouth_corners_have_no_opening_beside_the_seam(menpo_dir, name):
    """Between the paired seam and each outer mouth corner the opening's border runs along two
    stretches of different lengths (the upper one through the inner corner at the subject's right,
    the lower one at the left): on a closed mouth the shorter one is laid onto the other, so no slit
    shows there (the template: 1.07 / 1.22 mm wide before, the white slits of ``registration.png``)."""
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks
    from facereg.registration.mouth import corner_stretches

    unit, suffix = ("mm", "obj") if name == "james" else ("um", "ply")
    mesh = load_mesh(menpo_dir / f"{name}.{suffix}", unit=unit, load_texture=False)
    registration = register(mesh, read_landmarks(menpo_dir / f"{name}.ljson", unit=unit), base="ibug68", levels=4)
    stretches = corner_stretches(registration.base, registration.faces)
    assert stretches is not None and [len(m) for _, m in stretches] == [17, 17]   # one base edge at level 4
    for held, moving in stretches:
        polyline = registration.vertices[held]
        a, b = polyline[:-1], polyline[1:]
        points = registration.vertices[moving]
        t = np.clip(np.einsum("kij,ij->ki", points[:, None] - a[None], b - a) / ((b - a) ** 2).sum(axis=1), 0.0, 1.0)
        distance = np.linalg.norm(points[:, None] - (a[None] + t[..., None] * (b - a)[None]), axis=2).min(axis=1)
        assert distance.max() <= 0.5, distance.max()
    assert registration.fold_count <= 5


def _inner_lips_apart(landmarks, mm: float):
    """`landmarks` with the upper inner lip points moved `mm`/2 up and the lower ones `mm`/2 down."""
    from facereg.io.landmarks import Landmarks

    names, positions = list(landmarks.names), np.array(landmarks.positions, dtype=np.float64)
    up = positions[names.index("lip_inner_2")] - positions[names.index("lip_inner_6")]
    up /= np.linalg.norm(up)
    for i, sign in ((1, 1), (2, 1), (3, 1), (5, -1), (6, -1), (7, -1)):
        positions[names.index(f"lip_inner_{i}")] += sign * 0.5 * mm * up
    return Landmarks(scheme=landmarks.scheme, names=landmarks.names, positions=positions)


def test_seam_closes_where_the_scan_shows_the_lips_touching_and_stays_open_over_a_mouth_opening(james):
    """Inner lip landmarks 4 mm apart: on the closed scan the seam closes; with the scan cut open
    between the lips (an open mouth's hole) the pairs stay apart."""
    mesh, landmarks = james
    apart = _inner_lips_apart(landmarks, 4.0)
    closed = register(mesh, apart, base="ibug68", levels=4)
    paths = lip_seam_paths(closed.base, closed.faces)
    assert seam_gaps(closed.vertices, paths).max() <= 0.5
    # cut the scan along the lips' crease (the polyline through the inner corners and the midpoints
    # of the inner lip pairs): its triangles with a corner within 2 mm of it, a slit of a few mm
    names = list(landmarks.names)
    point = {i: landmarks.positions[names.index(f"lip_inner_{i}")] for i in range(8)}
    crease = [point[0]] + [0.5 * (point[i] + point[8 - i]) for i in (1, 2, 3)] + [point[4]]
    distance = np.full(len(mesh.vertices), np.inf)
    for a, c in zip(crease[:-1], crease[1:]):
        t = np.clip((mesh.vertices - a) @ (c - a) / ((c - a) @ (c - a)), 0.0, 1.0)
        distance = np.minimum(distance, np.linalg.norm(mesh.vertices - (a + t[:, None] * (c - a)), axis=1))
    near = (distance[mesh.faces] < 2.0).any(axis=1)
    opened = register(FaceMesh(mesh.vertices, mesh.faces[~near]), apart, base="ibug68", levels=4)
    gaps = seam_gaps(opened.vertices, lip_seam_paths(opened.base, opened.faces))
    assert np.median(gaps) > 2.0


def test_registration_of_a_scan_with_holes_has_unit_normals_and_few_fold_overs(james):
    mesh, landmarks = james
    holey = with_holes(mesh, landmarks)
    registration = register(holey, landmarks, base="ibug68", levels=4)
    assert (registration.status & OUTSIDE).any()       # the holes are seen as holes
    normals = geometry.vertex_normals(registration.vertices, registration.faces)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    assert registration.fold_count <= 5     # the target; 2 measured (6 before the kernel stage)
    # with the mouth bag appended (what exports write) every normal is unit length too
    glb = with_interior({"vertices": registration.vertices, "faces": registration.faces},
                        registration.base.name)
    assert len(glb["vertices"]) > registration.vertex_count
    assert np.allclose(np.linalg.norm(unit_normals(glb["vertices"], glb["faces"]), axis=1), 1.0, atol=1e-6)


def test_fold_repair_removes_fold_overs_and_keeps_vertices_on_the_scan(james):
    mesh, landmarks = james
    holey = with_holes(mesh, landmarks)
    plain = register(holey, landmarks, base="ibug68", levels=4, repair_folds=False)
    repaired = register(holey, landmarks, base="ibug68", levels=4)
    assert repaired.fold_count <= plain.fold_count / 8   # 47 -> 2 measured
    on_scan = repaired.on_scan_mask
    assert holey.closest_points(repaired.vertices[on_scan]).distance_mm.max() < 0.05
    assert repaired.coverage >= plain.coverage - 0.005


def test_fold_and_flip_masks_find_a_flipped_triangle():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 0, 0], [2, 1, 0]], dtype=float)
    faces = np.array([[0, 1, 2], [1, 3, 2], [1, 4, 3], [4, 5, 3]])
    assert not local_flip_mask(vertices, faces).any()
    flipped = faces.copy()
    flipped[1] = flipped[1, ::-1]
    assert local_flip_mask(vertices, flipped).tolist() == [False, True, False, False]
    parent = np.zeros(4, dtype=np.int64)
    assert base_fold_mask(vertices, flipped, parent, faces[:1], 3).tolist() == [False, True, False, False]
    quality = mesh_quality(vertices, flipped, fold_mask=base_fold_mask(vertices, flipped, parent, faces[:1], 3))
    assert quality["fold_overs"] == 1 and quality["local_flips"] == 1
    assert quality["min_angle_deg"] == pytest.approx(45.0)
    assert quality["normal_jumps"] == 2 and quality["degenerate"] == 0


def test_mouth_bag_closes_the_opening_consistently_and_follows_the_lips(james):
    mesh, landmarks = james
    registration = register(mesh, landmarks, base="ibug68", levels=4)
    n = registration.vertex_count
    bag = mouth_bag(registration.base, registration.faces, n)
    faces = np.vstack([registration.faces, bag.faces])
    # the inner lip contour is no longer a border, and every edge is used once in each direction
    # (the bag continues the face's orientation)
    loop_vertices = np.concatenate(lip_seam_paths(registration.base, registration.faces))
    border = geometry.boundary_edges(faces)
    assert not np.isin(border, loop_vertices).all(axis=1).any()
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    assert len(np.unique(directed, axis=0)) == len(directed)
    # the bag is linear in the face: moving the face moves the bag the same way
    shift = np.array([3.0, -2.0, 5.0])
    assert np.allclose(bag.vertices(registration.vertices + shift), bag.vertices(registration.vertices) + shift)
    # it lies behind the lips (into the head, against the face normal)
    lips = registration.vertices[loop_vertices].mean(axis=0)
    normal = geometry.vertex_normals(registration.vertices, registration.faces)[loop_vertices].mean(axis=0)
    assert ((bag.vertices(registration.vertices) - lips) @ normal).max() < 1.0


def test_picture_sheets_show_an_open_mouth_closed_by_the_bag_not_the_background(james, tmp_path):
    """The renderer's sheets attach the same mouth bag as the exports: in MPEG-4 surprise (jaw
    open) the pixels between the lips are the bag's, not the white background seen through the face."""
    from facereg.mpeg4.animate import expression
    from facereg.mpeg4.face import load_face
    from facereg.registration.dataset import save_registration
    from facereg.render.raster import fit_camera, project_points, render_mesh
    from facereg.registration.interior import frames_with_interior

    mesh, landmarks = james
    save_registration(tmp_path / "james.obj", register(mesh, landmarks, base="ibug68", levels=4))
    face = load_face(tmp_path / "james.obj")
    opened = expression(face, "surprise", 1.0)
    names = list(landmarks.names)
    lips = opened[[names.index(f"lip_inner_{i}") for i in range(8)]]   # the first 68 vertices
    camera = fit_camera(face.vertices)

    def white_between_lips(vertices, faces, **options):
        image = render_mesh(vertices, faces, camera=camera, size=256, **options)
        col, row = np.round(project_points(lips.mean(axis=0), camera, size=256)[0][0]).astype(int)
        window = image[row - 2:row + 3, col - 4:col + 5]
        return float((window.min(axis=2) >= 250).mean())

    assert white_between_lips(opened, face.faces) > 0.5        # see-through without the bag
    frames, faces, options = frames_with_interior(np.stack([face.vertices, opened]), face.faces, {})
    assert len(faces) > len(face.faces)
    assert white_between_lips(frames[1], faces, **options) == 0.0


def test_untangle_free_opens_a_fold_and_leaves_the_rest_alone():
    from facereg.registration.quality import untangle_free

    # a flat 9 x 9 grid (1 mm) with one interior vertex pushed 1.6 mm past its right neighbour
    flat, faces, index = flat_grid(9)
    reference = geometry.face_normals(flat, faces)
    folded = flat.copy()
    folded[index[4, 4], 0] += 1.6
    flipped = np.einsum("ij,ij->i", geometry.face_normals(folded, faces), reference) < 0
    assert flipped.any()
    repaired = untangle_free(folded, faces, reference)
    assert not (np.einsum("ij,ij->i", geometry.face_normals(repaired, faces), reference) < 0).any()
    moved = np.linalg.norm(repaired - folded, axis=1) > 1e-12
    # only the folded neighbourhood moves (the vertex and at most its ring), the border never
    assert moved.sum() <= 7 and not moved[geometry.boundary_edges(faces).ravel()].any()


def test_a_derived_point_over_a_scan_hole_takes_the_depth_around_it_and_not_beyond_the_border():
    from facereg.registration.subdivide import _hole_depth, _ScanIndex

    # a flat 41 x 41 mm scan at z = 0 facing +z, with a 8 mm wide square hole in the middle
    vertices, faces, _ = flat_grid(42)
    vertices[:, :2] -= 20.5
    centroid = vertices[faces].mean(axis=1)
    scan = _ScanIndex(FaceMesh(vertices, faces[np.abs(centroid[:, :2]).max(axis=1) > 4.0]))
    frontal = np.array([0.0, 0.0, 1.0])
    points = np.array([[0.5, 0.5, 17.0],      # over the hole, 17 mm in front: goes to the surface
                       [60.0, 0.0, 17.0]])    # beyond the scan's border: stays
    moved = _hole_depth(scan, points, frontal, 100.0)
    assert np.allclose(moved[0], [0.5, 0.5, 0.0], atol=1e-9)
    assert np.allclose(moved[1], points[1])


@pytest.mark.parametrize("name, right_most, left_most", [("james", 30, 30), ("template", 30, 60)])
def test_registered_mouth_corners_show_little_background(menpo_dir, name, right_most, left_most):
    """The wedge at the subject's right mouth corner (issue 15: white in ``registration.png``, the
    background seen through the hole between ``lip_outer_00``, ``lip_inner_0`` and ``lip_outer_01``)
    is covered by its base triangle, and the slivers beside the seam by laying the corners' shorter
    stretch onto the longer one: rendered from the front on a magenta background, a 13 mm window
    around each outer corner shows 8 / 2 px of background on james and 3 / 19 on the template
    (2 / 78 and 596 / 669 with the triangle alone, 1679 and 2892 at the right corner without it)."""
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks
    from facereg.render.raster import Camera, render_mesh

    unit = "mm" if name == "james" else "um"
    suffix = "obj" if name == "james" else "ply"
    mesh = load_mesh(menpo_dir / f"{name}.{suffix}", unit=unit, load_texture=False)
    landmarks = read_landmarks(menpo_dir / f"{name}.ljson", unit=unit)
    registration = register(mesh, landmarks, base="ibug68", levels=4)
    names = list(registration.base.point_names)
    for corner, most in (("lip_outer_00", right_most), ("lip_outer_06", left_most)):
        camera = Camera(center=registration.vertices[names.index(corner)], distance_mm=60.0, yaw_deg=0.0,
                        pitch_deg=0.0, fov_deg=25.0)   # 400 px over 26.6 mm
        image = render_mesh(registration.vertices, registration.faces, camera=camera, size=400,
                            background=(255, 0, 255))
        background = np.all(image[100:300, 100:300] == [255, 0, 255], axis=2)
        assert background.sum() <= most, (corner, int(background.sum()))


def test_a_standing_lip_triangle_is_checked_against_its_neighbours():
    from facereg.registration.quality import fold_reference_normals

    # a flat square (two triangles facing +z) and a thin wall hanging from its lower edge, its
    # points nearly on one line seen from the front (like lip_outer_00, lip_inner_0, lip_outer_01)
    vertices = np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0], [1, -0.05, -1]], dtype=float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [1, 0, 4]])
    own = geometry.face_normals_unnormalized(vertices, faces)
    assert np.array_equal(fold_reference_normals(vertices, faces), own)   # no candidates: unchanged
    reference = fold_reference_normals(vertices, faces, candidates=np.array([True, True, True]))
    assert np.array_equal(reference[:2], own[:2])      # the flat ones keep their own normal
    unit = reference[2] / np.linalg.norm(reference[2])
    assert abs(own[2, 2]) < 0.1 * np.linalg.norm(own[2]) and unit == pytest.approx([0, 0, 1])   # the wall: +z
    assert np.linalg.norm(reference[2]) == pytest.approx(np.linalg.norm(own[2]))
    kept = fold_reference_normals(vertices, faces, candidates=np.array([True, True, False]))
    assert np.array_equal(kept, own)                    # only candidates may stand


def test_a_landmark_that_turns_its_base_triangles_over_moves_and_the_registration_does_not_fold(james):
    from facereg.registration.subdivide import _turned_base

    mesh, landmarks = james
    names = list(landmarks.names)
    # An automatic landmark the scanner did not see (the far nostril of a profile scan) lands on the
    # scan 6-19 mm off, past its neighbour: here nose_base_0 is put on the scan 19 mm away, beyond
    # nose_base_1, which turns the base triangles between them over (168 fold-overs without the step).
    positions = np.array(landmarks.positions, dtype=np.float64)
    a, b = names.index("nose_base_0"), names.index("nose_base_1")
    positions[a] = mesh.closest_points((positions[b] + 0.8 * (positions[b] - positions[a]))[None]).points[0]
    moved = landmarks.with_positions(positions)
    registration = register(mesh, moved, base="ibug68", levels=4)
    assert registration.fold_count <= 5
    count = registration.topology.base_count
    base_points = registration.vertices[:count]
    assert not _turned_base(base_points, registration.base.triangles)[0].any()
    # only the misplaced point moved, and it stays on the scan
    placed = register(mesh, moved, base="ibug68", levels=0, untangle_base=False, repair_folds=False).vertices
    shifted = np.flatnonzero(np.linalg.norm(base_points - placed, axis=1) > 1e-9)
    assert [registration.base.point_names[i] for i in shifted] == ["nose_base_0"]
    assert registration.on_scan_mask[shifted].all()
    # with the true landmarks nothing is turned: the registration is the one without the step
    plain = register(mesh, landmarks, base="ibug68", levels=4)
    assert np.array_equal(plain.vertices, register(mesh, landmarks, base="ibug68", levels=4,
                                                   untangle_base=False).vertices)


def test_a_hole_is_filled_smoothly_close_to_the_missing_surface_and_adds_no_fold(james, monkeypatch):
    """Vertices over a 12 mm hole in the cheek sit on the smoothest surface through the rest
    (``fill_holes``): near the surface that was cut away, not on the faceted coarse triangles. (The
    on-scan fold repair after the fill, tested below, is off in both registrations: the fill's share.)"""
    import facereg.registration.interior as interior

    monkeypatch.setattr(interior, "untangle_on_scan", _without_on_scan_repair)
    monkeypatch.setattr(interior, "release_folds_off_scan", _without_release)
    mesh, landmarks = james
    holey = with_holes(mesh, landmarks, cheek_mm=12.0)
    faceted = register(holey, landmarks, base="ibug68", levels=4, fill_holes=False)
    filled = register(holey, landmarks, base="ibug68", levels=4)
    unseen = (filled.status & OUTSIDE) > 0
    names = list(filled.base.point_names)
    cheek = 0.5 * (filled.vertices[names.index("jaw_03")] + filled.vertices[names.index("nose_base_0")])
    over_cheek = unseen & (np.linalg.norm(filled.vertices - cheek, axis=1) < 25.0)
    assert over_cheek.sum() >= 30
    before = mesh.closest_points(faceted.vertices[over_cheek]).distance_mm.mean()
    after = mesh.closest_points(filled.vertices[over_cheek]).distance_mm.mean()
    assert after < 0.6 < before        # 0.31 vs 1.11 mm measured
    # only the unseen vertices move, and no triangle turns over that did not before
    assert np.array_equal(filled.vertices[~unseen], faceted.vertices[~unseen])
    assert filled.fold_count <= faceted.fold_count
    assert local_flip_mask(filled.vertices, filled.faces).sum() <= local_flip_mask(faceted.vertices, faceted.faces).sum()
    normals = geometry.vertex_normals(filled.vertices, filled.faces)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)


def _without_on_scan_repair(mesh, vertices, faces, free, **options):
    """A stand-in for interior.untangle_on_scan that moves nothing."""
    return np.array(vertices), np.array(options["scan_face"]), np.array(options["scan_barycentric"])


def _without_release(mesh, vertices, faces, free, **options):
    """A stand-in for interior.release_folds_off_scan that moves nothing."""
    return (np.array(vertices), np.array(options["scan_face"]), np.array(options["scan_barycentric"]),
            np.array(options["status"]))


def test_a_filled_border_stays_along_its_held_points_and_does_not_sag_into_scallops():
    """A flat grid whose top three rows the scan does not reach (but near its side borders), the
    border held only at every fifth vertex (base points): the fill keeps the flat, straight border
    (the umbrella over a border vertex's one-sided ring pulled it up to 0.49 mm into the mesh between
    the held points: the scalloped forehead edge of the registered template)."""
    from facereg.registration.interior import fill_unseen

    vertices, faces, index = flat_grid(21)
    free = np.zeros(index.size, dtype=bool)
    free[index[-3:, 3:-3].ravel()] = True
    free[index[-1, ::5]] = False
    filled = fill_unseen(vertices, faces, free, reference=np.tile([0.0, 0.0, 1.0], (len(faces), 1)))
    assert np.abs(filled - vertices).max() < 1e-6


def test_unfold_unseen_opens_a_crumpled_off_scan_patch_and_leaves_the_held_vertices_alone():
    from facereg.registration.interior import unfold_unseen

    # a flat 12 x 12 grid (1 mm, its own flat base surface); a 4 x 4 block of off-scan vertices
    # mirrored about the block's centre line turns its triangles over, as far-side guesses do
    flat, faces, index = flat_grid(12)
    reference = geometry.face_normals(flat, faces)
    free = np.zeros(index.size, dtype=bool)
    free[index[4:8, 4:8].ravel()] = True
    crumpled = flat.copy()
    crumpled[free, 0] = 11.0 - crumpled[free, 0]
    crumpled[free, 2] = 2.0
    folded = np.einsum("ij,ij->i", geometry.face_normals(crumpled, faces), reference) < 0
    assert folded.sum() >= 10
    opened = unfold_unseen(crumpled, faces, free, reference=reference, flat=flat)
    assert not (np.einsum("ij,ij->i", geometry.face_normals(opened, faces), reference) < 0).any()
    assert np.array_equal(opened[~free], crumpled[~free])      # vertices on the scan never move
    # nothing folded: nothing moves
    assert np.array_equal(unfold_unseen(flat, faces, free, reference=reference, flat=flat), flat)


def _profile_like(james):
    """james without his left side, the landmarks there guessed 10 mm off (the automatic
    landmarker's guesses for points the scanner did not see): the cut scan and the landmarks."""
    mesh, landmarks = james
    names = list(landmarks.names)
    positions = np.array(landmarks.positions, dtype=np.float64)
    right, left = positions[names.index("eye_right_0")], positions[names.index("eye_left_3")]
    axis = (left - right) / np.linalg.norm(left - right)
    middle = 0.5 * (right + left)
    centroid = mesh.vertices[mesh.faces].mean(axis=1)
    cut = FaceMesh(mesh.vertices, mesh.faces[(centroid - middle) @ axis < 20.0])
    unseen = (positions - middle) @ axis > 22.0
    assert unseen.sum() >= 12
    positions[unseen] += 10.0 * np.random.default_rng(0).normal(size=(int(unseen.sum()), 3))
    return cut, landmarks.with_positions(positions)


def test_untangle_unseen_opens_a_crumpled_off_scan_patch_and_leaves_the_held_vertices_alone():
    from facereg.registration.interior import untangle_unseen

    # a flat 14 x 14 grid (1 mm); a 6 x 6 block of off-scan vertices jittered by 0.8 mm across and
    # 0.5 mm up turns triangles over and flips them against their neighbours
    flat, faces, index = flat_grid(14)
    reference = geometry.face_normals(flat, faces)
    free = np.zeros(index.size, dtype=bool)
    free[index[4:10, 4:10].ravel()] = True
    rng = np.random.default_rng(0)
    crumpled = flat.copy()
    crumpled[free, :2] += rng.normal(scale=0.8, size=(int(free.sum()), 2))
    crumpled[free, 2] += rng.normal(scale=0.5, size=int(free.sum()))
    folded = np.einsum("ij,ij->i", geometry.face_normals(crumpled, faces), reference) < 0
    assert folded.sum() >= 10 and local_flip_mask(crumpled, faces).sum() >= 10
    opened = untangle_unseen(crumpled, faces, free, reference=reference)
    assert not (np.einsum("ij,ij->i", geometry.face_normals(opened, faces), reference) < 0).any()
    assert not local_flip_mask(opened, faces).any()
    assert np.array_equal(opened[~free], crumpled[~free])      # vertices on the scan never move
    # nothing folded: nothing moves
    assert np.array_equal(untangle_unseen(flat, faces, free, reference=reference), flat)


def test_a_side_the_scanner_did_not_see_has_at_most_five_fold_overs_and_its_seen_side_and_landmarks_stay(
        james, monkeypatch):
    """Issue 15's target on a profile-like scan (:func:`_profile_like`): what the repair, the fill
    and unfold_unseen leave folded (35 fold-overs, off the scan: beside the unseen eye and mouth
    corner) is opened by untangle_unseen; the vertices on the scan, the base points (landmarks) and
    the flags are those of the registration without it, and it adds no local flip or crease. (The
    on-scan fold repair after it is off in both registrations: untangle_unseen's share.)"""
    import facereg.registration.interior as interior

    monkeypatch.setattr(interior, "untangle_on_scan", _without_on_scan_repair)
    monkeypatch.setattr(interior, "release_folds_off_scan", _without_release)
    cut, guessed = _profile_like(james)
    registration = register(cut, guessed, base="ibug68", levels=4)
    monkeypatch.setattr(interior, "untangle_unseen", lambda vertices, *args, **options: np.array(vertices))
    without = register(cut, guessed, base="ibug68", levels=4)
    assert without.fold_count >= 20                            # 35 measured
    assert registration.fold_count <= 5                        # 1 measured
    assert local_flip_mask(registration.vertices, registration.faces).sum() <= \
        local_flip_mask(without.vertices, without.faces).sum()  # 4 vs 24
    assert normal_jump_count(registration.vertices, registration.faces) <= \
        normal_jump_count(without.vertices, without.faces)      # 201 vs 254
    moved = np.any(registration.vertices != without.vertices, axis=1)
    assert moved.any() and not registration.on_scan_mask[moved].any()
    assert not moved[:registration.topology.base_count].any()
    assert np.array_equal(registration.status, without.status)


def test_a_side_the_scanner_did_not_see_with_misplaced_guesses_folds_less_and_the_seen_side_stays(james,
                                                                                                 monkeypatch):
    """A profile-like scan: james without his left side, the landmarks there guessed 10 mm off
    (the automatic landmarker's guesses for points the scanner did not see). The off-scan vertices
    of what is still folded after the repair and the fill move toward the flat base surface. (The
    stages after it are off in both registrations: unfold_unseen's share.)"""
    import facereg.registration.interior as interior

    monkeypatch.setattr(interior, "untangle_on_scan", _without_on_scan_repair)
    monkeypatch.setattr(interior, "release_folds_off_scan", _without_release)
    cut, guessed = _profile_like(james)
    # unfold_unseen's own share: the stage after it (untangle_unseen, tested below) is off in both
    monkeypatch.setattr(interior, "untangle_unseen", lambda vertices, *args, **options: np.array(vertices))
    registration = register(cut, guessed, base="ibug68", levels=4)
    monkeypatch.setattr(interior, "unfold_unseen", lambda vertices, *args, **options: np.array(vertices))
    without = register(cut, guessed, base="ibug68", levels=4)
    assert without.fold_count >= 40                            # 64 measured
    assert registration.fold_count <= 0.7 * without.fold_count  # 35 measured
    assert local_flip_mask(registration.vertices, registration.faces).sum() <= \
        local_flip_mask(without.vertices, without.faces).sum()
    moved = np.any(registration.vertices != without.vertices, axis=1)
    assert moved.any() and not registration.on_scan_mask[moved].any()
    assert np.array_equal(registration.status, without.status)


def _folded(vertices, faces, reference):
    return np.einsum("ij,ij->i", geometry.face_normals_unnormalized(vertices, faces), reference) < 0


def test_untangle_on_scan_opens_a_fold_on_a_curved_scan_keeping_its_vertices_on_it_and_the_landmarks_fixed():
    from facereg.registration.interior import untangle_on_scan

    # the scan: a finely triangulated bowl z = (x^2 + y^2) / 60 (mm); the registration: a 14 x 14 grid
    # (1 mm) on it, a 6 x 6 block of vertices slid along the scan by up to ~1 mm, which turns
    # triangles over; four vertices inside the block stand for landmarks (held)
    fine, fine_faces, _ = flat_grid(57)
    fine = fine / 4.0 - 0.5
    fine[:, 2] = (fine[:, 0] ** 2 + fine[:, 1] ** 2) / 60.0
    scan = FaceMesh(fine, fine_faces)
    flat, faces, index = flat_grid(14)
    flat[:, 2] = (flat[:, 0] ** 2 + flat[:, 1] ** 2) / 60.0
    reference = geometry.face_normals(flat, faces)
    landmarks = index[[5, 5, 8, 8], [5, 8, 5, 8]]
    free = np.zeros(index.size, dtype=bool)
    free[index[4:10, 4:10].ravel()] = True
    free[landmarks] = False
    rng = np.random.default_rng(3)
    slid = flat.copy()
    slid[free, :2] += rng.normal(scale=0.7, size=(int(free.sum()), 2))
    closest = scan.closest_points(slid)
    slid = closest.points
    assert scan.closest_points(slid).distance_mm.max() < 1e-9      # the fold lies on the scan
    before = _folded(slid, faces, reference)
    assert before.sum() >= 6
    on_scan = np.ones(index.size, dtype=bool)
    opened, scan_face, scan_bary = untangle_on_scan(scan, slid, faces, free, reference=reference, on_scan=on_scan,
                                                    scan_face=closest.face_index,
                                                    scan_barycentric=closest.barycentric)
    after = _folded(opened, faces, reference)
    assert after.sum() < before.sum() and after.sum() <= 1
    assert local_flip_mask(opened, faces).sum() <= local_flip_mask(slid, faces).sum()
    assert scan.closest_points(opened).distance_mm.max() < 1e-6   # every vertex still on the scan
    assert np.array_equal(opened[~free], slid[~free])              # landmarks and the rest never move
    moved = np.any(opened != slid, axis=1)
    assert moved.any()
    # the scan triangle and barycentric coordinates follow the moved vertices
    assert np.allclose(np.einsum("kj,kjd->kd", scan_bary, fine[fine_faces[scan_face]]), opened, atol=1e-6)
    # nothing folded: nothing moves
    same = untangle_on_scan(scan, flat, faces, free, reference=reference, on_scan=on_scan,
                            scan_face=closest.face_index, scan_barycentric=closest.barycentric)
    assert np.array_equal(same[0], flat)


def test_a_pleat_across_a_crease_of_the_scan_opens_off_it_flagged_and_the_held_vertices_stay():
    """release_folds_off_scan: on a scan with a sharp crease (a V-shaped valley), vertices slid
    across the crease fold triangles that no position on the scan opens well; the fold count drops,
    every moved vertex is either back on the scan or flagged OUTSIDE (and only those), held vertices
    and the inputs do not change, and nothing folded means nothing moves."""
    from facereg.registration.interior import release_folds_off_scan

    def valley(points):
        out = points.copy()
        out[:, 2] = 0.8 * np.abs(points[:, 0] - 6.5)
        return out

    fine, fine_faces, _ = flat_grid(57)
    scan = FaceMesh(valley(fine / 4.0 - 0.5), fine_faces)
    flat, faces, index = flat_grid(14)
    rest = valley(flat)
    reference = geometry.face_normals(rest, faces)
    free = np.zeros(index.size, dtype=bool)
    free[index[4:10, 4:10].ravel()] = True
    free[index[[6, 7], [6, 7]]] = False                        # two held points (landmarks) inside
    slid = flat.copy()
    across = index[5:9, 6:8]                                   # the columns beside the crease swap sides
    slid[across[:, 0], 0], slid[across[:, 1], 0] = 7.4, 5.6
    slid = scan.closest_points(valley(slid)).points
    closest = scan.closest_points(slid)
    before = _folded(slid, faces, reference)
    assert before.sum() >= 4
    status = np.ones(index.size, dtype=np.uint8)               # PROJECTED
    inputs = [a.copy() for a in (slid, closest.face_index, closest.barycentric, status)]
    vertices, scan_face, scan_bary, flags = release_folds_off_scan(
        scan, slid, faces, free, reference=reference, status=status, scan_face=closest.face_index,
        scan_barycentric=closest.barycentric, outside_flag=OUTSIDE)
    assert _folded(vertices, faces, reference).sum() < before.sum()
    for given, kept in zip((slid, closest.face_index, closest.barycentric, status), inputs):
        assert np.array_equal(given, kept)                     # the inputs are not modified
    assert np.array_equal(vertices[~free], slid[~free])
    moved = np.any(vertices != slid, axis=1)
    assert moved.any() and not moved[~free].any()
    distance = scan.closest_points(vertices).distance_mm
    off = distance > 1e-9
    assert np.array_equal((flags & OUTSIDE) > 0, off)          # flagged exactly where off the scan
    assert np.array_equal(flags[~moved], status[~moved])
    assert distance.max() < 2.0
    # the scan triangle of every moved vertex is its closest one
    assert np.array_equal(scan_face[moved], scan.closest_points(vertices[moved]).face_index)
    same = release_folds_off_scan(scan, rest, faces, free, reference=reference, status=status,
                                  scan_face=closest.face_index, scan_barycentric=closest.barycentric,
                                  outside_flag=OUTSIDE)
    assert np.array_equal(same[0], rest) and np.array_equal(same[3], status)


def test_a_fold_slid_along_james_is_opened_on_the_scan_by_the_registration_stage(james):
    """A real scan: two vertices of james's registered cheek slid along the scan past their
    neighbours (on the scan, triangles turned over); untangle_on_scan with the registration's fold
    reference opens them, every vertex stays on the scan and no base point (landmark) moves."""
    from facereg.registration.interior import untangle_on_scan
    from facereg.registration.quality import fold_reference_normals

    mesh, landmarks = james
    registration = register(mesh, landmarks, base="ibug68", levels=4)
    assert registration.fold_count == 0
    b = registration.topology.base_count
    reference = fold_reference_normals(registration.vertices[:b], registration.base.triangles,
                                       candidates=registration.base.region_mask("lips"))[
        registration.topology.face_parent]
    names = list(registration.base.point_names)
    cheek = registration.vertices[names.index("cheek_right")]
    vertices = registration.vertices.copy()
    adjacency = geometry.vertex_adjacency(registration.faces, len(vertices)).tocsr()
    distance = np.linalg.norm(vertices - cheek, axis=1)
    distance[:b] = np.inf
    slid = []
    for vertex in np.argsort(distance)[:40:20]:           # two vertices near the cheek point, apart
        neighbours = adjacency.indices[adjacency.indptr[vertex]:adjacency.indptr[vertex + 1]]
        target = vertices[vertex] + 2.0 * (vertices[neighbours[0]] - vertices[vertex])
        vertices[vertex] = mesh.closest_points(target[None]).points[0]
        slid.append(vertex)
    before = _folded(vertices, registration.faces, reference)
    assert before.sum() >= 4
    closest = mesh.closest_points(vertices)
    free = np.arange(len(vertices)) >= b
    opened, _, _ = untangle_on_scan(mesh, vertices, registration.faces, free, reference=reference,
                                    on_scan=registration.on_scan_mask, scan_face=closest.face_index,
                                    scan_barycentric=closest.barycentric)
    assert _folded(opened, registration.faces, reference).sum() < before.sum()
    assert not _folded(opened, registration.faces, reference).any()
    moved = np.any(opened != vertices, axis=1)
    on_scan = registration.on_scan_mask
    assert (moved & on_scan).sum() >= 2
    assert mesh.closest_points(opened[moved & on_scan]).distance_mm.max() < 1e-6   # still on the scan
    assert np.array_equal(opened[:b], vertices[:b])
    # on the scan only the vertices within a few rings (3-5 mm edges here) of the folds move (the
    # fill energy evens their spacing), those beyond 10 mm by a fraction of a millimetre
    ends = np.vstack([vertices[slid], registration.vertices[slid]])    # where they were and went
    around = np.linalg.norm(vertices[moved & on_scan][:, None] - ends[None], axis=2).min(axis=1)
    shift = np.linalg.norm(opened - vertices, axis=1)[moved & on_scan]
    assert around.max() < 25.0 and shift[around > 10.0].max() < 0.5   # 15.8 mm, 0.30 mm measured


def test_a_chin_point_whose_frontal_ray_passes_under_the_chin_stays_on_the_face_not_on_the_chest(james):
    """A derived base point is projected along the face's frontal axis. Where that ray misses the
    chin (cut away here around ``chin_right``'s ray) and meets a surface far behind (a chest plane
    80 mm back), the point takes its closest scan point on the face instead, and the base triangles
    around it do not fold."""
    from facereg.registration.rigid import face_frame

    mesh, landmarks = james
    base = register(mesh, landmarks, base="ibug68", levels=4).base
    names = list(base.point_names)
    k = names.index("chin_right")
    affine = base.point_positions(landmarks)[k]
    frontal = face_frame(landmarks)[2, :3]
    centroid = mesh.vertices[mesh.faces].mean(axis=1)
    offset = centroid - affine
    across = np.linalg.norm(offset - (offset @ frontal)[:, None] * frontal, axis=1)
    kept = mesh.faces[across > 4.0]                      # the chin around the ray cut away
    helper = np.eye(3)[int(np.argmin(np.abs(frontal)))]
    u = geometry.normalize_rows(np.cross(frontal, helper)[None])[0]
    v = np.cross(frontal, u)
    centre = affine - 80.0 * frontal                     # a chest 80 mm behind, facing the front
    corners = np.array([centre + 60.0 * (sx * u + sy * v) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    n = len(mesh.vertices)
    chest = np.array([[n, n + 1, n + 2], [n, n + 2, n + 3]])
    if np.cross(corners[1] - corners[0], corners[2] - corners[0]) @ frontal < 0:
        chest = chest[:, ::-1]
    scan = FaceMesh(np.vstack([mesh.vertices, corners]), np.vstack([kept, chest]))
    assert scan.cast_rays((affine + 300.0 * frontal)[None], (-frontal)[None]).hit[0]   # the ray meets the chest
    registration = register(scan, landmarks, base="ibug68", levels=4)
    point = registration.vertices[k]
    assert (point - affine) @ frontal > -20.0                # not on the chest (80 mm behind)
    assert mesh.closest_points(point[None]).distance_mm[0] < 1e-6   # on the face
    assert registration.fold_count <= 5
