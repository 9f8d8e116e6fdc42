"""Features against analytic truths: the WKS's bands, its unit mass integral, the centroid features' columns and
the surface samples' distribution."""
import numpy as np
import pytest

from njf.features import (FeatureOptions, centroid_features, point_code_problem, sample_surface, vertex_wks,
                          wave_kernel_signature)
from njf.operators import MeshOperators, face_normals
from njf.shapes import sphere, two_spheres


def test_wks_bands_are_unit_gaussians_in_log_energy_over_the_middle_52_percent():
    """With one eigenvector per vertex (the identity), column e of the WKS is band e's weights over the log
    eigenvalues: they sum to 1, peak at the band centre (the first at 24% of the log range, the last at 76%) and
    are a Gaussian of width sigma = 6 * range / 50 = 0.12 * range (the documented defaults)."""
    x = np.linspace(0.0, 10.0, 1001)  # log eigenvalues, range 10, step 0.01
    w = wave_kernel_signature(np.exp(x), np.eye(len(x)), dim=50)  # variance 6
    assert w.shape == (1001, 50)
    np.testing.assert_allclose(w.sum(axis=0), 1.0, rtol=1e-12)
    centres = x[np.argmax(w, axis=0)]
    np.testing.assert_allclose(centres[[0, -1]], [2.4, 7.6], atol=0.006)
    np.testing.assert_allclose(np.diff(centres), 5.2 / 49, atol=0.011)
    second = np.diff(np.log(w), 2, axis=0)  # -(step / sigma)^2 everywhere for a Gaussian
    np.testing.assert_allclose(0.01 / np.sqrt(-second), 1.2, rtol=1e-6)


def test_wks_is_quadratic_in_the_eigenvectors():
    rng = np.random.default_rng(0)
    evals, E = np.exp(np.sort(rng.uniform(0, 3, 6))), rng.standard_normal((5, 6))
    w = wave_kernel_signature(evals, E, 7, 2.0)
    np.testing.assert_allclose(wave_kernel_signature(evals, -3.0 * E, 7, 2.0), 9.0 * w, rtol=1e-12)


def test_wks_of_one_distinct_eigenvalue_weighs_every_pair_alike():
    E = np.random.default_rng(1).standard_normal((4, 3))
    w = wave_kernel_signature(np.full(3, 2.5), E, 5)
    np.testing.assert_allclose(w, np.repeat((E**2).mean(axis=1, keepdims=True), 5, axis=1), rtol=1e-12)


def regular_tetrahedron():
    V = np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])
    F = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    return V, F


@pytest.mark.parametrize("mesh", ["sphere", "two spheres", "tetrahedron"])
def test_every_wks_band_integrates_to_one_over_the_unit_area_surface(mesh):
    """The eigenvectors are M-orthonormal for unit total area and each band's weights sum to 1, so every band
    of the WKS has mass-weighted integral 1 (on the tetrahedron its one distinct eigenvalue takes the limit path)."""
    V, F = {"sphere": lambda: sphere(2), "two spheres": lambda: two_spheres(1), "tetrahedron": regular_tetrahedron}[mesh]()
    ops = MeshOperators.build(V, F)
    w = vertex_wks(ops, FeatureOptions(wks_dim=12, n_eigen=16))
    np.testing.assert_allclose((ops.masses / ops.masses.sum()) @ w, 1.0, rtol=1e-9)


def test_centroid_features_average_the_corners_and_carry_the_right_hand_normals():
    """A WKS that is a linear field (the positions themselves) averages over a face's corners to its centroid."""
    V, F = sphere(1)
    ops = MeshOperators.build(V, F)
    C = centroid_features(ops, V.copy())
    assert C.shape == (len(F), 9)
    np.testing.assert_allclose(C[:, 6:9], C[:, :3], atol=1e-7)
    np.testing.assert_allclose(C[:, 3:6], face_normals(V, F), atol=1e-6)


def test_samples_interpolate_the_wks_at_their_positions():
    V, F = sphere(1)
    ops = MeshOperators.build(V, F)
    S = sample_surface(ops, V.copy(), 2000)
    np.testing.assert_allclose(S[:, 6:9], S[:, :3], atol=1e-6)


def test_samples_are_uniform_by_area():
    """Two triangles of areas 0.5 and 1.5: a quarter of the samples on the first, whose sample mean is its
    centroid (uniform inside it); 40,000 samples, tolerances over 6 standard errors."""
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [5, 0, 0], [2, 1, 0]])
    F = np.array([[0, 1, 2], [3, 4, 5]])
    ops = MeshOperators.build(V, F)
    S = sample_surface(ops, np.zeros((6, 0)), 40_000)
    first = S[:, 0] < 1.5
    assert abs(first.mean() - 0.25) < 0.015
    np.testing.assert_allclose(S[first, :3].mean(axis=0), [1 / 3, 1 / 3, 0], atol=0.01)
    np.testing.assert_allclose(S[~first, :3].mean(axis=0), [3.0, 1 / 3, 0], atol=0.02)


@pytest.mark.parametrize("points", [0, -1, 65_537, 2.0, True])
def test_pointnet_codes_need_one_point_at_least(points):
    assert point_code_problem({"kind": "pointnet", "points": points, "features": {}}) == (
        f"'points' must be an integer from 1 to 65,536, got {points!r}")
    assert point_code_problem({"kind": "pointnet", "points": 1, "features": {}}) is None
