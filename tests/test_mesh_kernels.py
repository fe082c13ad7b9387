"""Fast mesh kernels give exactly what the straightforward computations give: edges from one
integer sort, vertex normals without a sparse matrix, embree rays without trimesh."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse

from facereg import geometry
from facereg.mesh import FaceMesh, mesh_report
from tests.helpers import grid_mesh


def _holed_grid():
    mesh = grid_mesh(30, textured=False)
    centre = mesh.vertices[mesh.faces].mean(axis=1)
    keep = np.linalg.norm(centre[:, :2] - [20.0, -10.0], axis=1) > 15.0
    faces = np.vstack([mesh.faces[keep], [[5, 5, 6]]])   # plus a degenerate face
    return FaceMesh(mesh.vertices, faces)


def _reference_edges(faces):
    pairs = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return np.unique(pairs, axis=0, return_inverse=True, return_counts=True)


def test_edge_table_matches_rowwise_unique():
    mesh = _holed_grid()
    edges, inverse, counts = _reference_edges(mesh.faces)
    table = geometry.edge_table(mesh.faces)
    assert np.array_equal(table.edges, edges)
    assert np.array_equal(table.face_edge, inverse.reshape(-1, 3))
    assert np.array_equal(table.face_count, counts)
    assert np.array_equal(geometry.unique_edges(mesh.faces), edges)
    assert np.array_equal(geometry.boundary_edges(mesh.faces), edges[counts == 1])
    assert np.array_equal(mesh.boundary_edges, edges[counts == 1])
    assert np.array_equal(mesh.edges, edges)


def test_boundary_loops_and_components_of_a_holed_grid():
    mesh = _holed_grid()
    assert geometry.boundary_loop_count(mesh.faces, mesh.vertex_count) == 2   # border + hole
    report = mesh_report(mesh)
    assert (report.boundary_loops, report.components, report.degenerate_faces) == (2, 1, 1)


def test_vertex_normals_are_the_incidence_product_bit_for_bit():
    mesh = _holed_grid()
    m = mesh.face_count
    incidence = scipy.sparse.csr_matrix((np.ones(3 * m), (mesh.faces.ravel(), np.repeat(np.arange(m), 3))),
                                        shape=(mesh.vertex_count, m))
    reference = geometry.normalize_rows(incidence @ geometry.face_normals_unnormalized(mesh.vertices, mesh.faces))
    assert np.array_equal(geometry.vertex_normals(mesh.vertices, mesh.faces), reference)


def test_sample_texture_bit_for_bit_with_float_image():
    rng = np.random.default_rng(3)
    texture = rng.integers(0, 256, (17, 23, 3), dtype=np.uint8)
    uv = rng.uniform(-0.1, 1.1, (500, 2))
    height, width = texture.shape[:2]
    x = np.clip(uv[:, 0], 0, 1) * (width - 1)
    y = (1 - np.clip(uv[:, 1], 0, 1)) * (height - 1)
    x0 = np.clip(np.floor(x).astype(int), 0, width - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, height - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    image = texture.astype(np.float64) / 255.0
    top = image[y0, x0] * (1 - fx) + image[y0, x0 + 1] * fx
    bottom = image[y0 + 1, x0] * (1 - fx) + image[y0 + 1, x0 + 1] * fx
    assert np.array_equal(geometry.sample_texture(texture, uv), top * (1 - fy) + bottom * fy)


def test_cast_rays_are_trimesh_embree_bit_for_bit():
    trimesh = pytest.importorskip("trimesh")
    ray_pyembree = pytest.importorskip("trimesh.ray.ray_pyembree")
    mesh = _holed_grid()
    rng = np.random.default_rng(7)
    k = 4000
    origins = mesh.vertices[rng.integers(0, mesh.vertex_count, k)] + rng.normal(scale=5.0, size=(k, 3))
    directions = geometry.normalize_rows(rng.normal(size=(k, 3)))
    directions[:5] = [0.0, 0.0, 1.0]
    reference = ray_pyembree.RayMeshIntersector(trimesh.Trimesh(
        vertices=np.array(mesh.vertices), faces=np.array(mesh.faces), process=False, validate=False))
    # cast_rays normalises its directions again (an ulp may change): give trimesh the same ones.
    locations, ray_index, tri_index = reference.intersects_location(
        origins, geometry.normalize_rows(directions), multiple_hits=False)
    hits = mesh.cast_rays(origins, directions)
    assert len(ray_index) > k // 10
    expected_face = np.full(k, -1)
    expected_face[ray_index] = tri_index
    assert np.array_equal(hits.face_index, expected_face)
    assert np.array_equal(hits.points[ray_index], locations)
    assert np.isnan(hits.points[~hits.hit]).all() and np.isinf(hits.distance_mm[~hits.hit]).all()


@pytest.mark.parametrize("unit", [None, "mm"])
def test_format_mesh_report_is_what_facereg_info_prints(tmp_path, unit):
    from typer.testing import CliRunner

    from facereg.cli import app
    from facereg.io import load_mesh, save_mesh
    from facereg.mesh import format_mesh_report

    path = tmp_path / "grid.obj"
    save_mesh(path, grid_mesh(12))
    args = ["info", str(path)] + (["--unit", unit] if unit else [])
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    text = format_mesh_report(mesh_report(load_mesh(path, unit=unit)), path=path, unit_given=bool(unit))
    assert "boundary loops:  1" in text and "UVs + texture" in text
    assert result.stdout.strip() == text


@pytest.mark.parametrize("seed", range(4))
def test_component_labels_are_scipys(seed):
    import scipy.sparse.csgraph

    rng = np.random.default_rng(seed)
    n = 3000
    # Many small components, long chains (slow to flatten) and isolated vertices.
    chain = rng.permutation(n)[: n // 2]
    edges = np.concatenate([np.stack([chain[:-1], chain[1:]], 1)[rng.random(len(chain) - 1) > 0.01],
                            rng.integers(0, n, (n // 3, 2))])
    graph = scipy.sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    count, expected = scipy.sparse.csgraph.connected_components(graph, directed=False)
    labels = geometry.graph_component_labels(edges, n)
    assert labels.max() + 1 == count > 10
    assert np.array_equal(labels, expected)


def test_sorted_unique_is_np_unique():
    rng = np.random.default_rng(1)
    for values in (rng.integers(0, 50, 1000), rng.integers(-5, 5, (20, 3)), np.zeros(0, np.int64),
                   rng.normal(size=100).round(1)):
        assert np.array_equal(geometry.sorted_unique(values), np.unique(values))
        assert geometry.sorted_unique(values).dtype == np.unique(values).dtype


def test_boundary_edges_are_the_same_with_or_without_the_edge_table():
    # Registration reads a scan's border without building its edge table; `info` and others may
    # have built it: both give the same edges in the same (lexicographic) order.
    plain, tabled = _holed_grid(), _holed_grid()
    tabled.edge_table
    assert "edge_table" not in plain.__dict__
    assert np.array_equal(plain.boundary_edges, tabled.boundary_edges)
    assert "edge_table" not in plain.__dict__
    assert np.array_equal(plain.boundary_vertex_mask, tabled.boundary_vertex_mask)
    assert len(plain.boundary_edges) > 0


@pytest.mark.parametrize("face_count", [500, 5000])   # row gathers, and column by column for many faces
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_corner_sum_is_the_gathered_sum_bit_for_bit(face_count, dtype):
    rng = np.random.default_rng(3)
    values = rng.standard_normal((40, 3)) * 10.0 ** rng.integers(-30, 30, (40, 3))
    values[rng.random(values.shape) < 0.3] = -0.0          # signed zeros: numpy's sum starts from 0.0
    values[0] = [np.inf, -np.inf, np.nan]
    values = values.astype(dtype)
    faces = rng.integers(0, 40, (face_count, 3))
    with np.errstate(invalid="ignore", over="ignore"):
        expected = values[faces].sum(axis=1)
        got = geometry.corner_sum(values, faces)
        assert geometry.corner_sum(values[:, :2], faces).tobytes() == values[:, :2][faces].sum(axis=1).tobytes()
    assert got.tobytes() == expected.tobytes() and got.dtype == expected.dtype
    assert got.shape == (face_count, 3)


def test_corner_any_all_max_are_the_per_face_reductions():
    rng = np.random.default_rng(5)
    faces = rng.integers(0, 60, (2000, 3))
    mask = rng.random(60) < 0.2
    labels = rng.integers(-1, 7, 60)
    assert np.array_equal(geometry.corner_any(mask, faces), mask[faces].any(axis=1))
    dense = rng.random(60) < 0.8
    assert np.array_equal(geometry.corner_all(dense, faces), dense[faces].all(axis=1))
    assert np.array_equal(geometry.corner_max(labels, faces), labels[faces].max(axis=1))
    assert not mask.all() and geometry.corner_all(dense, faces).any() and not geometry.corner_all(dense, faces).all()


@pytest.mark.parametrize("face_count", [500, 5000])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_face_normals_unnormalized_are_np_cross_bit_for_bit(face_count, dtype):
    rng = np.random.default_rng(4)
    vertices = (rng.standard_normal((300, 3)) * 10.0 ** rng.integers(-20, 20, (300, 3))).astype(dtype)
    vertices[rng.random(vertices.shape) < 0.2] = -0.0
    vertices[0] = [np.inf, -np.inf, np.nan]
    faces = rng.integers(0, 300, (face_count, 3))
    corners = vertices[faces]
    with np.errstate(invalid="ignore", over="ignore"):
        expected = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        got = geometry.face_normals_unnormalized(vertices, faces)
    assert got.tobytes() == expected.tobytes() and got.dtype == expected.dtype and got.shape == (face_count, 3)


def test_kdtree_answers_are_the_brute_force_nearest_vertices_and_sorted_ball_queries():
    """The mesh's kd-tree (built without compact nodes) finds, for points on and several mm off the
    surface, the nearest vertex and its distance bit for bit as a brute-force search does, and ball
    queries of several points give each point's vertices in ascending order, as the default tree."""
    from scipy.spatial import cKDTree

    mesh = grid_mesh(30, textured=False)
    rng = np.random.default_rng(3)
    points = mesh.vertices[rng.integers(0, mesh.vertex_count, 400)] + rng.normal(0.0, 4.0, (400, 3))
    distance, index = mesh.kdtree.query(points)
    squared = ((points[:, None, :] - mesh.vertices[None, :, :]) ** 2).sum(axis=2)
    assert np.array_equal(index, squared.argmin(axis=1))
    assert np.array_equal(distance, cKDTree(mesh.vertices).query(points)[0])
    assert np.allclose(distance, np.sqrt(squared.min(axis=1)), rtol=1e-15, atol=0.0)
    groups = mesh.kdtree.query_ball_point(points[:20], 6.0)
    expected = [np.flatnonzero(np.sqrt(row) <= 6.0) for row in squared[:20]]
    assert all(list(g) == list(e) for g, e in zip(groups, expected))


def test_grow_rings_adds_the_vertices_within_that_many_edges_and_leaves_the_input_alone():
    # a path 0 - 1 - 2 - 3 - 4 - 5 and a lone vertex 6
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5]])
    adjacency = scipy.sparse.coo_matrix((np.ones(10), (edges.ravel(), edges[:, ::-1].ravel())), shape=(7, 7)).tocsr()
    mask = np.zeros(7, dtype=bool)
    mask[[1, 6]] = True
    grown = geometry.grow_rings(mask, adjacency, 2)
    assert np.flatnonzero(grown).tolist() == [0, 1, 2, 3, 6]
    assert np.flatnonzero(mask).tolist() == [1, 6]
    assert np.array_equal(geometry.grow_rings(mask, adjacency, 0), mask)
