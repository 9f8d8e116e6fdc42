"""Tests of the procedural default meshes (njf/shapes.py)."""
import os
import time
from pathlib import Path

import igl
import numpy as np
import pytest
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from njf import shapes
from njf.errors import MeshError, OptionsError

needs_slow = pytest.mark.skipif(os.environ.get("NJF_SLOW") != "1", reason="slow; set NJF_SLOW=1 to run")


# ---------------------------------------------------------------- helpers

def edge_counts(F):
    """Undirected edges (e, 2) and how many faces hold each (e,)."""
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    return np.unique(E, axis=0, return_counts=True)


def graph_components(E, n):
    """Connected components of the graph with ``n`` nodes and edges ``E`` (e, 2)."""
    return connected_components(coo_matrix((np.ones(len(E)), E.T), shape=(n, n)), directed=False)[0]


def n_components(F, n):
    return graph_components(np.concatenate([F[:, [0, 1]], F[:, [1, 2]]]), n)


def euler(V, F):
    return len(V) - len(edge_counts(F)[0]) + len(F)


def signed_volume(V, F):
    return np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0


def min_angles(V, F):
    """Smallest angle of each face, degrees."""
    P = V[F]
    out = []
    for i in range(3):
        u, w = P[:, (i + 1) % 3] - P[:, i], P[:, (i + 2) % 3] - P[:, i]
        out.append(np.degrees(np.arctan2(np.linalg.norm(np.cross(u, w), axis=1), np.einsum("ij,ij->i", u, w))))
    return np.min(out, axis=0)


def assert_oriented_manifold(V, F):
    """Edge- and vertex-manifold, no unused vertex, each directed edge once (consistent orientation)."""
    assert F.dtype == np.int64 and V.dtype == np.float64
    assert V.shape[1] == 3 and F.shape[1] == 3
    assert np.array_equal(np.unique(F), np.arange(len(V)))
    assert igl.is_edge_manifold(F)[0]
    assert igl.is_vertex_manifold(F).all()
    directed = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)


def assert_closed_genus0(V, F):
    assert_oriented_manifold(V, F)
    assert np.all(edge_counts(F)[1] == 2)
    assert n_components(F, len(V)) == 1
    assert euler(V, F) == 2
    assert signed_volume(V, F) > 0.0


def assert_disk(V, F):
    assert_oriented_manifold(V, F)
    edges, counts = edge_counts(F)
    assert counts.max() == 2
    loop, boundary = np.unique(edges[counts == 1], return_inverse=True)
    boundary = boundary.reshape(-1, 2)
    assert np.all(np.bincount(boundary.ravel()) == 2)  # boundary vertices lie on cycles ...
    assert graph_components(boundary, len(loop)) == 1  # ... and there is one
    assert n_components(F, len(V)) == 1
    assert euler(V, F) == 1


def assert_well_shaped(V, F, p1=15.0, smallest=8.0):
    angles = min_angles(V, F)
    assert np.percentile(angles, 1) > p1
    assert angles.min() > smallest
    diag2 = np.sum((V.max(0) - V.min(0)) ** 2)
    area = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    assert area.min() > 1e-12 * diag2


# ---------------------------------------------------------------- critter

@pytest.fixture(scope="module")
def coarse():
    return shapes.critter("coarse")


@pytest.fixture(scope="module")
def medium():
    return shapes.critter("medium")


@pytest.mark.parametrize("name", ["coarse", "medium"])
def test_critter_topology_quality_and_count(name, request):
    V, F = request.getfixturevalue(name)
    assert abs(len(F) / shapes.CRITTER_RESOLUTIONS[name] - 1) < 0.15
    assert_closed_genus0(V, F)
    assert_well_shaped(V, F)
    assert np.abs(shapes.critter_field(V)).max() < 1e-9  # on the implicit surface


def test_critter_fine():
    start = time.perf_counter()
    V, F = shapes.critter("fine")
    assert time.perf_counter() - start < 20.0
    assert abs(len(F) / 100_000 - 1) < 0.15
    assert_closed_genus0(V, F)
    assert_well_shaped(V, F)


@pytest.mark.slow
@needs_slow
def test_critter_huge():
    start = time.perf_counter()
    V, F = shapes.critter("huge")
    assert time.perf_counter() - start < 60.0
    assert abs(len(F) / 400_000 - 1) < 0.15
    assert_closed_genus0(V, F)
    assert_well_shaped(V, F)


def test_critter_is_deterministic(coarse):
    V, F = shapes.critter("coarse")
    assert V.tobytes() == coarse[0].tobytes() and F.tobytes() == coarse[1].tobytes()


def test_critter_fits_unit_box_facing_x(coarse):
    V = coarse[0]
    size = V.max(0) - V.min(0)
    assert np.all(size <= 1.0) and size[0] == size.max()
    assert abs(V.min(0)[2] + V.max(0)[2]) < 0.01  # symmetric left/right


def test_resolutions_sample_the_same_surface(coarse, medium):
    assert abs(signed_volume(*coarse) / signed_volume(*medium) - 1) < 0.05
    assert np.abs(shapes.critter_field(coarse[0])).max() < 1e-9


def test_target_faces():
    V, F = shapes.critter(target_faces=5_000)
    assert abs(len(F) / 5_000 - 1) < 0.15
    assert_closed_genus0(V, F)


def test_the_critter_from_its_whole_size_on_has_every_part(fine_extent=(-0.462, 0.495)):
    """At 1,000-1,620 faces the tail's tip is cut off (no vertex within 0.1 of the tail's anchor) and the nose
    shortened; from MIN_FACES_WHOLE on both stay within 0.04 of the 100K critter's extent (2,020 is a bad case)."""
    for n in (shapes.MIN_FACES_WHOLE, 2_020, 2_100):
        V, F = shapes.critter(target_faces=n)
        assert min(len(r) for r in shapes.critter_handle_regions(V).values()) >= 5
        assert V[:, 0].min() < fine_extent[0] + 0.04 and V[:, 0].max() > fine_extent[1] - 0.04
    with pytest.raises(MeshError, match=r"no vertex within 0.1 of tail; is this the critter mesh, of at least 2,000 "
                                        r"triangles \(fewer lose the tail's tip\)\?$"):
        shapes.critter_handle_regions(shapes.critter(target_faces=1_000)[0])


def test_critter_rejects_bad_requests():
    with pytest.raises(OptionsError, match="coarse"):
        shapes.critter("tiny")
    with pytest.raises(OptionsError, match="target_faces"):
        shapes.critter(target_faces=10)
    with pytest.raises(OptionsError, match="target_faces"):
        shapes.critter(target_faces=5000.0)


def test_handle_regions(coarse, medium):
    for V, _ in (coarse, medium):
        regions = shapes.critter_handle_regions(V)
        assert set(regions) == {"foot_fl", "foot_fr", "foot_bl", "foot_br", "head", "tail"}
        assert all(idx.dtype == np.int64 and idx.size > 0 for idx in regions.values())
        together = np.concatenate(list(regions.values()))
        assert len(np.unique(together)) == len(together)  # disjoint
        mean = {name: V[idx].mean(axis=0) for name, idx in regions.items()}
        assert max(mean, key=lambda k: mean[k][0]) == "head"
        assert min(mean, key=lambda k: mean[k][0]) == "tail"
        feet = [f"foot_{leg}" for leg in ("fl", "fr", "bl", "br")]
        assert sorted(mean, key=lambda k: mean[k][1])[:4] == sorted(feet, key=lambda k: mean[k][1])
        assert mean["foot_fl"][2] < 0 < mean["foot_fr"][2] and mean["foot_bl"][2] < 0 < mean["foot_br"][2]
        assert min(mean["foot_fl"][0], mean["foot_fr"][0]) > max(mean["foot_bl"][0], mean["foot_br"][0])


def test_handle_regions_reject_other_meshes():
    """A mesh far away, and one in the critter's own frame: libigl's armadillo got six "critter" handles wherever
    its vertices happened to lie within 0.1 of the anchors (a data set named foot_fl..tail on it)."""
    with pytest.raises(MeshError, match=r"not the critter \(its vertices lie far from the critter's surface"):
        shapes.critter_handle_regions(shapes.sphere(2)[0] + 5.0)
    V = shapes.sphere(3)[0] * 0.4  # inside the critter's box, not its surface
    with pytest.raises(MeshError, match=r"^critter_handle_regions: not the critter \(its vertices lie a median "
                                        r"0\.\d+ from the critter's surface, a triangulation of it within 0\.01\)$"):
        shapes.critter_handle_regions(V)
    C, F = shapes.critter("coarse")
    for U, _ in (igl.upsample(C, F), igl.decimate(np.asfortranarray(C), np.asfortranarray(F, dtype=np.int32),
                                                   len(F) // 4)[:2]):
        assert len(shapes.critter_handle_regions(np.asarray(U))) == 6  # other triangulations of it still are
    armadillo = Path(__file__).resolve().parents[2] / "shared/meshes/deform/libigl-tutorial-data/armadillo.obj"
    if armadillo.exists():
        from njf.mesh import load_checked

        with pytest.raises(MeshError, match="not the critter"):
            shapes.critter_handle_regions(load_checked(armadillo)[0])


def test_skeleton_is_plain_consistent_data():
    names = [bone["name"] for bone in shapes.CRITTER_SKELETON]
    assert len(set(names)) == len(names) == 13
    seen = set()
    for bone in shapes.CRITTER_SKELETON:
        assert bone["parent"] is None or bone["parent"] in seen  # parents first
        assert len(bone["head"]) == len(bone["tail"]) == 3
        seen.add(bone["name"])
    assert shapes.critter_bone("tail_tip")["tail"] == shapes.CRITTER_PARTS["tail"]
    with pytest.raises(OptionsError, match="spine"):
        shapes.critter_bone("wing")


def test_skeleton_lies_inside_critter():
    joints = np.array([bone[end] for bone in shapes.CRITTER_SKELETON for end in ("head", "tail")])
    assert np.all(shapes.critter_field(joints) < 0.0)


# ---------------------------------------------------------------- patches, spheres

@pytest.mark.parametrize("kind", shapes.PATCH_KINDS)
def test_patch_is_a_well_shaped_disk(kind):
    V, F = shapes.patch(kind, n=2000)
    assert abs(len(F) / 2000 - 1) < 0.15
    assert_disk(V, F)
    assert_well_shaped(V, F, p1=25.0, smallest=20.0)
    normals = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    assert np.all(normals[:, 1] > 0)  # facing +y


@pytest.mark.parametrize("n", [1, 6, 24, 500])
def test_small_patches_are_disks(n):
    assert_disk(*shapes.patch("saddle", n=n))


def test_patch_seed():
    a, b = shapes.patch("bumpy", seed=3), shapes.patch("bumpy", seed=3)
    assert a[0].tobytes() == b[0].tobytes() and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], shapes.patch("bumpy", seed=4)[0])
    with pytest.raises(OptionsError, match="saddle"):
        shapes.patch("torus")
    for n in (0, 10**12):  # 10**12 ran out of memory
        with pytest.raises(OptionsError, match=rf"^patch: n must be a number of faces from 1 to 4,000,000, got {n}$"):
            shapes.patch("cap", n=n)
    with pytest.raises(OptionsError, match=r"^patch: seed must be an integer from 0 to 2\*\*64 - 1, got -1$"):
        shapes.patch("bumpy", seed=-1)  # numpy's ValueError


def test_sphere_and_two_spheres():
    V, F = shapes.sphere(3)
    assert len(F) == 1280
    assert_closed_genus0(V, F)
    V, F = shapes.two_spheres()
    assert_oriented_manifold(V, F)
    assert np.all(edge_counts(F)[1] == 2)
    assert n_components(F, len(V)) == 2
    assert euler(V, F) == 4
    assert signed_volume(V, F) > 0.0


# ---------------------------------------------------------------- saving

@pytest.mark.parametrize("suffix", [".obj", ".ply"])
def test_save_mesh_round_trip(tmp_path, suffix):
    V, F = shapes.patch("cap", n=200)
    path = tmp_path / "sub" / f"cap{suffix}"
    shapes.save_mesh(path, V, F)
    loaded = trimesh.load(path, process=False, force="mesh")
    assert np.array_equal(loaded.faces, F)
    assert np.allclose(loaded.vertices, V, atol=1e-7)
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]  # no temporary left


def test_save_mesh_writes_texture_coordinates_per_vertex_or_per_corner(tmp_path):
    """Per-corner coordinates keep their seams (the viewer saves a file map that has some); both read back exactly,
    by ours and by libigl's reader."""
    from njf.uvmap import read_uv

    V, F = shapes.patch("cap", n=200)
    UV = V[:, :2] / 3.0
    corners = UV[F] + np.arange(len(F))[:, None, None] * 1e-3  # every face apart: a seam on every edge
    for name, given in (("vertex.obj", UV), ("corner.obj", corners)):
        shapes.save_mesh(tmp_path / name, V, F, given)
        uv = read_uv(tmp_path / name)
        np.testing.assert_array_equal(uv.corners, given[F] if given.ndim == 2 else given)
        _, TC, _, F2, FTC, _ = igl.readOBJ(str(tmp_path / name))
        np.testing.assert_array_equal(F2, F)
        np.testing.assert_array_equal(TC[FTC], uv.corners)
    assert read_uv(tmp_path / "corner.obj").seams and not read_uv(tmp_path / "vertex.obj").seams


def test_save_mesh_rejects_unknown_format(tmp_path):
    with pytest.raises(MeshError, match="obj"):
        shapes.save_mesh(tmp_path / "mesh.stl", *shapes.sphere(1))
    assert not any(tmp_path.iterdir())
