"""Robust curvature and HK classes on noisy analytic surfaces (sphere, cylinder, saddle)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse

from facereg import geometry
from facereg.attributes import curvature as curv

NOISE_MM = 0.1
SPACING_MM = 1.0


def _grid_faces(rows: int, cols: int) -> np.ndarray:
    index = np.arange(rows * cols).reshape(rows, cols)
    a, b = index[:-1, :-1].ravel(), index[:-1, 1:].ravel()
    c, d = index[1:, :-1].ravel(), index[1:, 1:].ravel()
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


def _orient_outward(vertices, faces, outward):
    """Flip all faces if their normals disagree with the analytic outward normals."""
    normals = geometry.vertex_normals(vertices, faces)
    if np.einsum("ij,ij->i", normals, outward).mean() < 0:
        faces = faces[:, ::-1].copy()
    return faces


def _surface(kind: str, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """Noisy mesh, interior mask (> 15 mm from the border) and the analytic H, K."""
    if kind == "sphere":
        radius = 50.0
        # A grid in (x, y) lifted onto a 50-degree cap meshes evenly enough at 1 mm.
        half = radius * np.sin(np.deg2rad(50.0))
        xs = np.arange(-half, half + 1e-9, SPACING_MM)
        x, y = np.meshgrid(xs, xs)
        z = np.sqrt(np.maximum(radius ** 2 - x ** 2 - y ** 2, 0.0))
        points = np.stack([x, y, z], axis=-1).reshape(-1, 3)
        outward = points / radius
        rim = np.hypot(x, y).ravel()
        interior = rim < half - 15.0
        H, K = -1.0 / radius, 1.0 / radius ** 2
        rows = cols = len(xs)
        keep_faces_mask = rim.reshape(rows, cols) < half
    elif kind == "cylinder":
        radius = 40.0
        angle = np.arange(-1.0, 1.0 + 1e-9, SPACING_MM / radius)
        axial = np.arange(-40.0, 40.0 + 1e-9, SPACING_MM)
        a, t = np.meshgrid(angle, axial)
        points = np.stack([radius * np.sin(a), t, radius * np.cos(a)], axis=-1).reshape(-1, 3)
        outward = np.stack([np.sin(a), 0 * a, np.cos(a)], axis=-1).reshape(-1, 3)
        interior = ((np.abs(a) * radius < 40.0 - 15.0) & (np.abs(t) < 40.0 - 15.0)).ravel()
        H, K = -1.0 / (2 * radius), 0.0
        rows, cols = a.shape
        keep_faces_mask = None
    else:  # saddle z = (x^2 - y^2) / (2R)
        R = 50.0
        xs = np.arange(-35.0, 35.0 + 1e-9, SPACING_MM)
        x, y = np.meshgrid(xs, xs)
        z = (x ** 2 - y ** 2) / (2 * R)
        points = np.stack([x, y, z], axis=-1).reshape(-1, 3)
        outward = geometry.normalize_rows(np.stack([-x / R, y / R, np.ones_like(x)], -1).reshape(-1, 3))
        interior = ((np.abs(x) < 20.0) & (np.abs(y) < 20.0)).ravel()
        fx, fy = (x / R).ravel(), (-y / R).ravel()
        g = 1 + fx ** 2 + fy ** 2
        K = -(1 / R ** 2) / g ** 2
        H = ((1 + fy ** 2) / R - (1 + fx ** 2) / R) / (2 * g ** 1.5)
        rows = cols = len(xs)
        keep_faces_mask = None
    faces = _grid_faces(rows, cols)
    if keep_faces_mask is not None:
        faces = faces[keep_faces_mask.ravel()[faces].all(axis=1)]
    if keep_faces_mask is not None:   # drop the grid corners outside the cap
        used = np.unique(faces)
        remap = np.full(len(points), -1)
        remap[used] = np.arange(len(used))
        points, outward, interior, faces = points[used], outward[used], interior[used], remap[faces]
    faces = _orient_outward(points, faces, outward)
    noisy = points + outward * rng.normal(0.0, NOISE_MM, (len(points), 1))
    H = np.broadcast_to(H, (len(points),))
    K = np.broadcast_to(K, (len(points),))
    return noisy, faces, interior, H, K


EXPECTED_CLASS = {"sphere": curv.ELLIPTIC_CONVEX, "cylinder": curv.PARABOLIC_CONVEX,
                  "saddle": curv.MINIMAL_SADDLE}


@pytest.mark.parametrize("kind", ["sphere", "cylinder", "saddle"])
def test_robust_curvature_on_noisy_analytic_surfaces(kind):
    rng = np.random.default_rng(4)
    vertices, faces, interior, H_true, K_true = _surface(kind, rng)
    result = curv.principal_curvatures(vertices, faces, radius_mm=12.0)
    classes = curv.hk_classes(result.H, result.K)
    assert np.mean(classes[interior] == EXPECTED_CLASS[kind]) > 0.95
    assert np.median(np.abs(result.H - H_true)[interior]) < 1.5e-3      # 1/mm; |H| is 0.02 on the sphere
    assert np.median(np.abs(result.K - K_true)[interior]) < 1.0e-4      # 1/mm^2; K is 4e-4 on the sphere
    assert np.percentile(np.abs(result.H - H_true)[interior], 95) < 4e-3
    assert np.allclose(result.H, (result.k1 + result.k2) / 2) and np.all(result.k1 >= result.k2)


def test_table_one_signs_without_threshold():
    rng = np.random.default_rng(5)
    vertices, faces, interior, _, _ = _surface("sphere", rng)
    result = curv.principal_curvatures(vertices, faces)
    assert np.all(curv.hk_classes(result.H, result.K, flat_threshold=0.0)[interior] == curv.ELLIPTIC_CONVEX)
    # Turning the faces inside out flips the normals, hence H (concave seen from inside).
    flipped = curv.principal_curvatures(vertices, faces[:, ::-1])
    assert np.all(curv.hk_classes(flipped.H, flipped.K, flat_threshold=0.0)[interior] == curv.ELLIPTIC_CONCAVE)
    assert np.allclose(flipped.K[interior], result.K[interior], rtol=1e-6, atol=1e-12)


def test_hk_classes_table():
    t = curv.DEFAULT_FLAT_THRESHOLD
    H = np.array([-0.02, 0.02, -0.005, 0.005, 0.0, -0.0125, 0.0125, 0.0, 0.0])
    K = np.array([4e-4, 4e-4, -3e-4, -3e-4, -4e-4, 0.0, 0.0, 0.0, 1e-7])
    expected = [curv.ELLIPTIC_CONVEX, curv.ELLIPTIC_CONCAVE, curv.HYPERBOLIC_CONVEX,
                curv.HYPERBOLIC_CONCAVE, curv.MINIMAL_SADDLE, curv.PARABOLIC_CONVEX,
                curv.PARABOLIC_CONCAVE, curv.FLAT, curv.FLAT]
    assert curv.hk_classes(H, K, flat_threshold=t).tolist() == expected
    assert set(curv.hk_classes(H[:4], K[:4], flat_threshold=0.0).tolist()) == {1, 2, 3, 4}


def test_principal_directions_on_cylinder():
    rng = np.random.default_rng(6)
    vertices, faces, interior, _, _ = _surface("cylinder", rng)
    result = curv.principal_curvatures(vertices, faces)
    # k2 (most negative) runs around the cylinder, k1 ~ 0 along its axis (y).
    assert np.median(np.abs(result.d1[interior, 1])) > 0.95
    assert np.median(np.abs(result.d2[interior, 1])) < 0.1


@pytest.mark.parametrize("kind", curv.HK_ATTRIBUTE_KINDS)
def test_hk_attribute_separates_classes(kind):
    H = np.array([-0.05, -0.05, 0.05])
    K = np.array([0.0025, 0.0024, 0.0025])
    mu = curv.hk_attribute(H, K, kind=kind, curvature_scale_mm=40.0)
    assert mu.shape == (3, 2) and np.isfinite(mu).all()
    assert np.linalg.norm(mu[0] - mu[1]) < 0.1 * np.linalg.norm(mu[0] - mu[2])


def _one_ring_mean_curvature(vertices, faces):
    """Cotangent-Laplacian mean curvature, signed against the vertex normal (same convention)."""
    import igl

    laplacian = igl.cotmatrix(vertices, faces)
    mass = igl.massmatrix(vertices, faces, igl.MASSMATRIX_TYPE_VORONOI)
    hn = -(scipy.sparse.diags(1.0 / mass.diagonal()) @ (laplacian @ vertices)) / 2.0
    # igl's cotangent Laplacian L x = M (Laplace-Beltrami of x) = -2 |H| n_outward M on a convex
    # bump, so hn points outward there; the minus gives this package's H < 0 for convex.
    return -np.einsum("ij,ij->i", hn, geometry.vertex_normals(vertices, faces))


def test_one_ring_operators_fail_at_scanner_noise():
    """Why the robust kind is used: one-ring curvature is at chance level at 0.1 mm noise."""
    import igl

    rng = np.random.default_rng(7)
    vertices, faces, interior, _, K_true = _surface("sphere", rng)
    mass = igl.massmatrix(vertices, faces, igl.MASSMATRIX_TYPE_VORONOI).diagonal()
    K_ring = igl.gaussian_curvature(vertices, faces) / mass
    H_ring = _one_ring_mean_curvature(vertices, faces)
    ring_class = curv.hk_classes(H_ring, K_ring, flat_threshold=0.0)
    robust = curv.principal_curvatures(vertices, faces)
    robust_class = curv.hk_classes(robust.H, robust.K, flat_threshold=0.0)
    ring_right = np.mean(ring_class[interior] == curv.ELLIPTIC_CONVEX)
    assert ring_right < 0.5                     # signs of K are near coin flips
    assert np.mean(K_ring[interior] > 0) < 0.7
    assert np.mean(robust_class[interior] == curv.ELLIPTIC_CONVEX) > 0.99
    # Without noise the one-ring operators are right: the failure is the noise, not the operators.
    clean = geometry.normalize_rows(vertices) * 50.0
    clean_class = curv.hk_classes(_one_ring_mean_curvature(clean, faces),
                                  igl.gaussian_curvature(clean, faces), flat_threshold=0.0)
    assert np.mean(clean_class[interior] == curv.ELLIPTIC_CONVEX) > 0.99


def test_vertices_without_faces_get_zero_curvature():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], dtype=float)
    faces = np.array([[0, 1, 2]])
    result = curv.principal_curvatures(vertices, faces)
    assert np.all(result.H == 0) and np.all(np.isfinite(result.d1))


def test_vertex_mask_computes_only_there_and_agrees_with_the_full_field():
    rng = np.random.default_rng(5)
    vertices, faces, interior, H_true, _ = _surface("sphere", rng)
    mask = np.linalg.norm(vertices[:, :2] - [5.0, -3.0], axis=1) < 8.0
    full = curv.principal_curvatures(vertices, faces, radius_mm=12.0)
    part = curv.principal_curvatures(vertices, faces, radius_mm=12.0, vertex_mask=mask)
    assert np.all(part.H[~mask] == 0.0) and np.all(part.K[~mask] == 0.0)
    assert np.median(np.abs(part.H[mask] - H_true[mask])) < 1.5e-3
    assert np.median(np.abs(part.H[mask] - full.H[mask])) < 1e-3
    empty = curv.principal_curvatures(vertices, faces, radius_mm=12.0, vertex_mask=np.zeros(len(vertices), bool))
    assert not empty.H.any()
