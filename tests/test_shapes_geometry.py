"""njf/shapes.py: the documented geometry of the patches and spheres, and exact mesh files."""
import numpy as np
import pytest

from njf import shapes
from njf.errors import OptionsError
from njf.mesh import load_checked


def test_patch_seeds_are_numpys_range():
    shapes.patch("bumpy", n=24, seed=2**64 - 1)
    with pytest.raises(OptionsError, match=r"^patch: seed must be an integer from 0 to 2\*\*64 - 1, got 18446744073709551616$"):
        shapes.patch("bumpy", n=24, seed=2**64)


@pytest.mark.parametrize("n, rings", [(140, 5), (2000, 18), (160, 5), (170, 5), (180, 5), (200, 6)])
def test_patch_face_counts_are_six_r_squared_for_the_nearest_ring_count(n, rings):
    """``6 R**2`` triangles for the ring count nearest sqrt(n / 6) (140 asks for 4.83 rings: 5, 150 triangles)."""
    V, F = shapes.patch("saddle", n=n)
    assert len(F) == 6 * rings**2 and len(V) == 1 + 3 * rings * (rings + 1)


def test_the_cap_is_a_sixty_degree_spherical_cap_of_radius_one_half():
    V, F = shapes.patch("cap", n=600)
    rho = 0.5 / np.sin(np.pi / 3)
    centre = np.array([0.0, -rho * np.cos(np.pi / 3), 0.0])
    np.testing.assert_allclose(np.linalg.norm(V - centre, axis=1), rho, rtol=0, atol=1e-12)
    rings = 10
    boundary = V[-6 * rings:]
    np.testing.assert_allclose(np.hypot(boundary[:, 0], boundary[:, 2]), 0.5, atol=1e-12)
    np.testing.assert_allclose(boundary[:, 1], 0.0, atol=1e-12)
    assert V[:, 1].max() == pytest.approx(rho * (1 - np.cos(np.pi / 3)), abs=1e-12)


def test_two_spheres_list_the_minus_x_sphere_first():
    V, F = shapes.two_spheres(1)
    k = len(V) // 2
    np.testing.assert_allclose(V[:k].mean(axis=0), [-0.3, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(V[k:].mean(axis=0), [0.3, 0.0, 0.0], atol=1e-12)
    assert F[: len(F) // 2].max() < k <= F[len(F) // 2:].min()


@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_save_mesh_writes_every_coordinate_exactly(tmp_path, suffix):
    """Exact, not trimesh's 8 decimals: a part 1e-8 across keeps its shape, and 1/3 comes back as 1/3."""
    V, F = shapes.sphere(1)
    for scale in (1.0 / 3.0, 1e-8, 12345.678):
        W = V * scale + np.pi * 1e-9
        shapes.save_mesh(tmp_path / f"m{suffix}", W, F)
        U, G, _, _ = load_checked(tmp_path / f"m{suffix}")
        np.testing.assert_array_equal(U, W)
        np.testing.assert_array_equal(G, F)


def test_handle_regions_are_the_vertices_within_the_radius_of_their_nearest_anchor():
    V, _ = shapes.critter(target_faces=2000)
    anchors = np.array(list(shapes.CRITTER_PARTS.values()))
    d = np.linalg.norm(V[:, None] - anchors[None], axis=2)
    for radius in (0.1, 0.13):
        regions = shapes.critter_handle_regions(V, radius)
        assert list(regions) == list(shapes.CRITTER_PARTS)
        for i, idx in enumerate(regions.values()):
            expected = np.flatnonzero((d.min(axis=1) <= radius) & (np.argmin(d, axis=1) == i))
            np.testing.assert_array_equal(idx, expected)
            assert d[idx, i].max() <= radius


def test_texture_coordinates_are_refused_for_a_ply_before_anything_is_written(tmp_path):
    from njf.errors import MeshError

    V, F = shapes.patch("cap", n=24)
    with pytest.raises(MeshError, match=r"m\.ply: UV coordinates are written to \.obj files, not \.ply$"):
        shapes.save_mesh(tmp_path / "m.ply", V, F, V[:, :2])
    assert not any(tmp_path.iterdir())
