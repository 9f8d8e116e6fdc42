"""Tests of the UV ground truth (njf/uvdata.py), ``generate uv`` and the reader of uv data sets."""
import argparse
import json
import shutil

import igl
import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from njf import datagen, uvdata
from njf.dataset import Dataset, DatasetError, read_uv_sample, sample_path
from njf.errors import NJFError, OptionsError
from njf.metrics import distortion, inverted_2d
from njf.poisson import PoissonSolver
from njf.shapes import PATCH_KINDS, critter, patch, save_mesh, sphere

from conftest import SHARED

CAT_HEAD = SHARED / "param/geometry-central/cat_head.obj"
TINY = {"target_faces": 1000, "min_faces": 20}  # procedural sources of about 1K and 4K triangles


# ---------------------------------------------------------------- helpers

def torus():
    m = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3, major_sections=32, minor_sections=12)
    return np.array(m.vertices), np.array(m.faces, dtype=np.int64)


def assert_disk(Fp, n):
    """One component, one boundary loop, manifold, Euler characteristic 1, every vertex used (libigl's checks)."""
    assert np.array_equal(np.unique(Fp), np.arange(n))
    assert igl.facet_components(Fp)[0] == 1
    assert len(igl.boundary_loop_all(Fp)) == 1
    assert igl.euler_characteristic(Fp) == 1
    assert igl.is_edge_manifold(Fp)[0] and igl.is_vertex_manifold(Fp).all()


def sym_dirichlet(V, F, UV):
    """Symmetric Dirichlet energy from singular values, independent of uvdata's determinant formula."""
    solver = PoissonSolver(V, F)
    s = np.linalg.svd(solver.jacobians(UV), compute_uv=False)
    a = solver.ops.areas
    return float(a @ np.sum(s**2 + s**-2.0, axis=1) / a.sum())


def files(root):
    paths = [*(root / "samples").iterdir(), root / "dataset.json"]
    return {str(p.relative_to(root)): p.read_bytes() for p in paths}


@pytest.fixture(scope="module")
def sources():
    """Procedural sources and the small param meshes, as (label, V, F)."""
    out = [("critter:1000", *critter(target_faces=1000)), ("critter:4000", *critter(target_faces=4000))]
    out += [(kind, *patch(kind, 1000)) for kind in PATCH_KINDS]
    if CAT_HEAD.exists():
        out.append(("cat_head", *datagen.load_checked(CAT_HEAD)[:2]))
    return out


@pytest.fixture(scope="module")
def uv_set(tmp_path_factory):
    """A uv data set of 6 samples on the tiny procedural sources (read only)."""
    out = tmp_path_factory.mktemp("uv") / "set"
    summary = datagen.generate("uv", out, 6, seed=3, options=TINY, progress=False)
    return out, summary


# ---------------------------------------------------------------- patches

def test_random_patches_are_disks(sources):
    """Random seeds and radii on every source give disks of the source's triangles; few seeds fail."""
    rng = np.random.default_rng(0)
    tried = failed = 0
    for _, V, F in sources:
        grower = uvdata.PatchGrower(V, F, min_faces=20)
        for _ in range(10):
            face = int(rng.integers(len(F)))
            radius = rng.uniform(0.1, 0.3) * grower.diagonal
            tried += 1
            try:
                Vp, Fp, ids = grower.grow(face, radius)
            except uvdata.PatchError as err:
                assert "too small" in str(err) and "\n" not in str(err)
                failed += 1
                continue
            assert_disk(Fp, len(Vp))
            assert np.array_equal(Vp, V[ids]) and np.all(np.diff(ids) > 0)
            source_faces = {tuple(f) for f in np.sort(F, axis=1)}
            assert all(tuple(f) in source_faces for f in np.sort(ids[Fp], axis=1))
            assert np.all(grower.distances(face, radius)[ids] <= radius)
    assert failed <= 0.2 * tried


@pytest.mark.parametrize("name", ["torus", "sphere", "critter"])
def test_growing_over_everything_cuts_instead_of_closing(name):
    """Unlimited radius on closed meshes (genus 1 and 0): the front meets itself and leaves cuts, still a disk."""
    V, F = {"torus": torus, "sphere": lambda: sphere(2), "critter": lambda: critter(target_faces=1000)}[name]()
    Vp, Fp, _ = uvdata.grow_patch(V, F, 0, np.inf)
    assert_disk(Fp, len(Vp))
    assert len(Fp) > 0.8 * len(F)


_TORUS = torus()


@settings(max_examples=40, deadline=None)
@given(face=st.integers(0, len(_TORUS[1]) - 1), radius=st.floats(0.0, 2.0))
def test_every_seed_and_radius_give_a_disk_on_a_torus(face, radius):
    Vp, Fp, _ = uvdata.grow_patch(*_TORUS, face, radius)
    assert_disk(Fp, len(Vp))


def test_small_patches_and_bad_input_are_rejected():
    V, F = patch("bumpy", 1000)
    with pytest.raises(uvdata.PatchError, match="too small: 1 face within"):
        uvdata.grow_patch(V, F, 0, 0.0, min_faces=2)
    assert len(uvdata.grow_patch(V, F, 0, 0.0)[1]) == 1  # the seed alone
    flipped = F.copy()
    flipped[::2] = flipped[::2, ::-1]  # inconsistent orientation: no edge to grow through
    with pytest.raises(uvdata.PatchError, match="too small"):
        uvdata.grow_patch(V, flipped, 0, np.inf, min_faces=2)
    fan = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1]])
    assert uvdata.disk_problems(fan, 4) == []
    assert uvdata.disk_problems(np.vstack([fan, [[1, 3, 2]]]), 4) == ["0 boundary loops", "Euler characteristic 2"]
    assert uvdata.disk_problems(np.array([[0, 1, 2], [3, 4, 5]]), 6) == [
        "2 components", "2 boundary loops", "Euler characteristic 2"]


SQUARE_UV = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]])  # the unit square split along its diagonal 0-2


def test_distances_start_at_the_seeds_centroid_and_a_triangle_is_as_far_as_its_farthest_corner():
    """From the centroid (2/3, 1/3) of triangle 0: its corners at their straight distances, vertex 3 through the
    nearer of corners 0 and 2, 1 + sqrt(5)/3 away. Triangle 1 is as far as vertex 3: a radius of exactly that takes
    it in, any less leaves the seed alone."""
    grower = uvdata.PatchGrower(np.c_[SQUARE_UV, np.zeros(4)], SQUARE_F)
    r5, r2 = np.sqrt(5) / 3, np.sqrt(2) / 3
    distance = grower.distances(0, np.inf)
    np.testing.assert_allclose(distance, [r5, r2, r5, 1 + r5], rtol=1e-12)
    assert len(grower.grow(0, distance[3])[1]) == 2
    assert len(grower.grow(0, np.nextafter(distance[3], 0.0))[1]) == 1
    assert np.isinf(grower.distances(0, 0.5)[3])  # beyond the radius


def test_face_neighbours():
    F = np.array([[0, 1, 2], [2, 1, 3], [1, 0, 4], [0, 1, 5]])  # edge 0-1 has three faces: a wall
    nbr = uvdata.face_neighbours(F)
    assert nbr[0].tolist() == [-1, 1, -1] and nbr[1].tolist() == [0, -1, -1]
    assert (nbr[2:] == -1).all()


# ---------------------------------------------------------------- SLIM

@pytest.fixture(scope="module")
def critter_patch():
    """A curved critter patch, aligned to the plane."""
    V, F = critter(target_faces=4000)
    grower = uvdata.PatchGrower(V, F)
    Vp, Fp, _ = grower.grow(100, 0.25 * grower.diagonal)
    return uvdata.align_to_plane(Vp, Fp)[0], Fp


@pytest.mark.parametrize("winding", ["as given", "reversed"])
def test_slim_has_no_flips_and_lowers_the_energy(critter_patch, winding):
    V, F = critter_patch
    F = F if winding == "as given" else F[:, ::-1].copy()
    UV, stats = uvdata.slim_uv(V, F)
    assert stats.converged and stats.rel_change < 1e-6 and stats.iterations >= 1 and stats.flips == 0
    assert not inverted_2d(PoissonSolver(V, F).jacobians(UV)).any()  # orientation agrees with F's winding
    assert stats.energy == pytest.approx(sym_dirichlet(V, F, UV), rel=1e-9)
    assert 4.0 <= stats.energy <= stats.energy_init
    _, short = uvdata.slim_uv(V, F, max_iterations=2)
    assert not short.converged and short.energy > stats.energy


def test_slim_starts_from_tutte_where_the_harmonic_map_inverts(monkeypatch):
    V, F = patch("bumpy", 600)
    V[:, 1] += 0.1 * np.random.default_rng(0).normal(size=len(V))  # obtuse triangles: negative cotangent weights
    UV, stats = uvdata.slim_uv(V, F)
    assert stats.start == "tutte" and stats.flips == 0 and stats.converged and stats.energy < stats.energy_init
    loop = igl.boundary_loop
    monkeypatch.setattr(uvdata.igl, "boundary_loop", lambda F: loop(F)[::-1])  # circle traversed the other way
    UV, reverse = uvdata.slim_uv(V, F)
    assert reverse.flips == 0 and reverse.energy == pytest.approx(stats.energy, rel=1e-4)


def test_slim_of_a_flat_disk_is_an_isometry():
    P, F = patch("saddle", 600)
    V = P * [1.0, 0.0, 1.0]  # flattened: SLIM's optimum is the disk itself
    UV, stats = uvdata.slim_uv(V, F)
    assert stats.energy == pytest.approx(4.0, abs=1e-4)
    assert np.abs(uvdata.procrustes_2d(V[:, [0, 2]] * [1, -1], UV) - V[:, [0, 2]] * [1, -1]).max() < 1e-2


def test_symmetric_dirichlet_of_known_jacobians():
    """|J|² + |J⁻¹|², area-weighted: 4 for a rotation, 2 (4 + 1/4) = 8.5 for diag(2, 1/2); infinite as soon as one
    triangle is mirrored or collapsed (det 0; also J = 0, where |J⁻¹|² = |J|² / det² reads 0/0)."""
    c, s = np.cos(0.3), np.sin(0.3)
    rotation = np.array([[c, -s], [s, c]])
    assert uvdata.symmetric_dirichlet(np.stack([rotation, np.diag([2.0, 0.5])]), np.array([3.0, 1.0])) == \
        pytest.approx((3 * 4.0 + 8.5) / 4, rel=1e-12)
    for bad in (np.diag([1.0, -1.0]), np.diag([1.0, 0.0]), np.zeros((2, 2))):
        assert uvdata.symmetric_dirichlet(np.stack([rotation, bad]), np.ones(2)) == np.inf


def test_slims_start_is_scaled_to_its_least_energy(critter_patch):
    """E(s UV) = s² a + b / s² is least at s⁴ = b / a: the start SLIM iterates from is scaled there."""
    from njf.operators import MeshOperators, jacobians

    ops = MeshOperators.build(*critter_patch)
    UV, _ = uvdata._start(ops)

    def energy(s):
        return uvdata.symmetric_dirichlet(jacobians(ops.grad2, s * UV, 2), ops.areas)

    assert energy(1.0) < min(energy(0.999), energy(1.001))


# ---------------------------------------------------------------- UV maps (njf.uvmap)

@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3])
def test_seams_are_told_relative_to_the_maps_extent(scale):
    """Corners of one vertex less than 1e-9 of the map's extent apart are one coordinate, farther apart a seam, at
    any scale of the map; a vertex no triangle uses has no coordinate."""
    from njf.uvmap import UVMap

    corners = scale * SQUARE_UV[SQUARE_F]
    for apart, seams in ((1e-10, False), (1e-8, True)):
        moved = corners.copy()
        moved[1, 0, 0] += apart * scale  # vertex 0's corner in the second triangle
        uv = UVMap.from_corners(SQUARE_F, moved, 4)
        assert uv.seams is seams
        if not seams:
            np.testing.assert_allclose(uv.vertices, scale * SQUARE_UV, rtol=0, atol=1e-9 * scale)
    assert UVMap.from_corners(SQUARE_F, corners, 5).seams


def test_uv_stats_count_distortion_above_the_threshold_only():
    from njf.uvmap import UVStats

    stats = UVStats(np.zeros((3, 2, 2)), np.array([10.0, np.nextafter(10.0, 11.0), np.inf]), np.array([0, 1, 1], bool))
    assert stats.above(10.0) == 2 and stats.flips == 2


# ---------------------------------------------------------------- alignment

def random_rotation(rng, d):
    Q, _ = np.linalg.qr(rng.normal(size=(d, d)))
    return Q * np.sign(np.linalg.det(Q))


def test_align_to_plane_is_a_proper_rigid_motion_onto_the_best_plane(critter_patch):
    rng = np.random.default_rng(1)
    V0, F = critter_patch
    Rm = random_rotation(rng, 3)
    V = V0 @ Rm.T + rng.normal(size=3)
    Va, R, t = uvdata.align_to_plane(V, F)
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(Va, V @ R.T + t) and np.allclose(Va.mean(axis=0), 0.0)
    variances = np.var(Va, axis=0)
    assert variances[0] >= variances[1] >= variances[2]
    for _ in range(5):  # no other plane through the centroid is closer to the vertices
        n = rng.normal(size=3)
        assert np.sum((Va @ (n / np.linalg.norm(n))) ** 2) >= np.sum(Va[:, 2] ** 2) - 1e-9
    normals = np.cross(Va[F[:, 1]] - Va[F[:, 0]], Va[F[:, 2]] - Va[F[:, 0]])
    assert normals[:, 2].sum() > 0


def test_align_to_plane_is_idempotent_and_independent_of_the_patch_placement(sources):
    """The in-plane sign is fixed by the patch: before, aligning an aligned patch again turned 4 of 8 critter
    patches by 180 degrees (vertices moved by up to 0.64), and so did a rigid motion of the input."""
    rng = np.random.default_rng(4)
    for _, V, F in sources[:2]:
        grower = uvdata.PatchGrower(V, F, min_faces=20)
        for _ in range(8):
            Vp, Fp, _ = grower.grow(int(rng.integers(len(F))), rng.uniform(0.1, 0.3) * grower.diagonal)
            Va = uvdata.align_to_plane(Vp, Fp)[0]
            moved = Vp @ random_rotation(rng, 3).T + rng.normal(size=3)
            for again in (Va, moved):
                assert np.abs(uvdata.align_to_plane(again, Fp)[0] - Va).max() < 1e-9
            assert np.sum(Va[:, 0] ** 3) > 0
            for scale in (1e200, 1e-150):  # 1e150 overflowed the third moment (a warning, and a turned patch)
                with np.errstate(over="raise", invalid="raise"):
                    assert np.abs(uvdata.align_to_plane(scale * moved, Fp)[0] / scale - Va).max() < 1e-9


@settings(max_examples=30, deadline=None)
@given(angle=st.floats(-np.pi, np.pi), shift=st.tuples(st.floats(-5, 5), st.floats(-5, 5)), mirror=st.booleans())
def test_procrustes_is_a_proper_rigid_motion_that_reduces_the_distance(angle, shift, mirror):
    rng = np.random.default_rng(2)
    P = rng.normal(size=(40, 2)) * [2.0, 1.0]
    c, s = np.cos(angle), np.sin(angle)
    noise = 0.01 * rng.normal(size=P.shape)
    UV = (P * ([-1.0, 1.0] if mirror else 1.0)) @ np.array([[c, -s], [s, c]]).T + shift + noise
    out = uvdata.procrustes_2d(P, UV)
    A, *_ = np.linalg.lstsq(np.c_[UV, np.ones(len(UV))], out, rcond=None)  # out = [UV 1] A exactly
    assert np.allclose(np.c_[UV, np.ones(len(UV))] @ A, out)
    L = A[:2]
    assert np.allclose(L.T @ L, np.eye(2)) and np.linalg.det(L) == pytest.approx(1.0)
    assert np.sum((out - P) ** 2) <= np.sum((UV - P) ** 2) + 1e-9
    if not mirror:
        assert np.abs(out - P).max() < 0.1
    for turn in (1e-3, -1e-3):  # a local optimum over rotations
        r = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
        assert np.sum(((out - P.mean(0)) @ r.T + P.mean(0) - P) ** 2) >= np.sum((out - P) ** 2) - 1e-12


# ---------------------------------------------------------------- generate uv

def test_generate_uv_writes_valid_samples(uv_set):
    out, summary = uv_set
    assert summary["skipped"] == 0 and len(summary["computed"]) == 6
    assert sum(r["seconds"] for r in summary["computed"]) < 20
    data = Dataset(out, kind="uv")
    assert data.z_dim is None and data.point_shape == (1024, 56)
    assert data.z_spec == {"kind": "pointnet", "points": 1024,
                           "features": {"wks_dim": 50, "n_eigen": 64, "wks_variance": 6.0}}
    labels = [s["label"] for s in data.spec["sources"]]
    assert labels == ["critter:1000", "critter:4000", "patch:bumpy:1000", "patch:cap:1000", "patch:saddle:1000"]
    with pytest.raises(DatasetError, match="no single source"):
        data.source()
    sources = {label: (V, F) for label, V, F in datagen.uv_sources([], 1000)}
    assert len(data.indices()) >= 5
    for k in data.indices():
        s = data.sample(k)
        V, F, UV = s["V"], s["F"], s["UV"]
        assert V.dtype == UV.dtype == np.float64 and F.dtype == np.int64 and s["points"].dtype == np.float32
        assert_disk(F, len(V))
        J = PoissonSolver(V, F).jacobians(UV)
        assert not inverted_2d(J).any() and s["flips"] == 0
        assert s["distortion_gt"] == int((distortion(J) > 10).sum())
        assert s["distortion_max"] == pytest.approx(distortion(J).max())
        assert s["energy"] <= s["energy_init"] and s["energy"] == pytest.approx(sym_dirichlet(V, F, UV), rel=1e-9)
        assert np.allclose(V.mean(axis=0), 0.0, atol=1e-12)
        assert np.allclose(UV.mean(axis=0), V[:, :2].mean(axis=0), atol=1e-12)
        assert np.sum((UV - V[:, :2]) ** 2) < np.sum((UV * [-1, 1] - V[:, :2]) ** 2)
        # The recorded seed and radius regrow the same patch on the named source.
        grower = uvdata.PatchGrower(*sources[str(s["source"])])
        Vp, Fp, _ = grower.grow(int(s["seed_face"]), float(s["radius"]))
        assert np.array_equal(Fp, F) and np.allclose(uvdata.align_to_plane(Vp, Fp)[0], V)
        assert np.abs(s["points"][:, 2]).max() <= np.abs(V[:, 2]).max() + 1e-6  # points on the aligned patch


def test_slim_ground_truth_statistics(uv_set):
    """Table 1's SLIM row: no flips; the count of triangles with distortion above 10 is reported."""
    out, _ = uv_set
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["kind"] == "uv" and manifest["n_ok"] + manifest["n_dropped"] == 6
    table = manifest["table1"]
    assert table["avg_flips"] == 0.0 and table["flipped_percent"] == 0.0
    assert table["avg_d10"] == np.mean([r["distortion_gt"] for r in manifest["samples"]])
    assert all(r["flips"] == 0 and r["rel_change"] < 1e-6 for r in manifest["samples"])
    assert manifest["iterations"]["max"] < 1000


def test_height_field_patches_only(tmp_path):
    """``max_projection_folds=0`` drops every patch whose projection onto its plane inverts a triangle (before
    SLIM), and keeps the rest with the same arrays as an unfiltered run."""
    from njf.operators import MeshOperators, jacobians

    run = dict(seed=4, progress=False)
    datagen.generate("uv", tmp_path / "all", 12, options=TINY, **run)
    summary = datagen.generate("uv", tmp_path / "hf", 12, options={**TINY, "max_projection_folds": 0.0}, **run)
    everything, height = Dataset(tmp_path / "all"), Dataset(tmp_path / "hf")
    folds = {}
    for k in everything.indices():
        s = everything.sample(k)
        folds[int(k)] = int((np.linalg.det(jacobians(MeshOperators.build(s["V"], s["F"]).grad2, s["V"][:, :2], 2))
                             < 0).sum())
    assert sorted(height.indices()) == [k for k, n in folds.items() if n == 0]
    assert any(n > 0 for n in folds.values()) and len(height.indices()) > 0
    for k in height.indices():
        assert np.array_equal(height.sample(k)["UV"], everything.sample(k)["UV"])
    reasons = [r["dropped"] for r in summary["computed"] if r["dropped"]]
    assert any("its projection onto its plane inverts" in r for r in reasons)


def test_shards_and_resume_give_identical_files(uv_set, tmp_path):
    out, _ = uv_set
    run = dict(count=6, seed=3, options=TINY, progress=False)
    first = datagen.generate("uv", tmp_path / "split", shard="2/2", **run)
    second = datagen.generate("uv", tmp_path / "split", shard="1/2", **run)
    assert [r["index"] for r in first["computed"]] == [1, 3, 5] and len(second["computed"]) == 3
    assert files(tmp_path / "split") == files(out)
    samples = sorted((tmp_path / "split" / "samples").iterdir())
    samples[0].unlink()
    samples[1].write_bytes(samples[1].read_bytes()[:200])
    stale = samples[2].parent / f".{samples[2].name}.x1.tmp"
    stale.write_bytes(b"half")
    again = datagen.generate("uv", tmp_path / "split", **run)
    assert sorted(r["index"] for r in again["computed"]) == [0, 1] and again["skipped"] == 4
    assert not stale.exists() and files(tmp_path / "split") == files(out)
    with pytest.raises(DatasetError, match=r"of another params\.max_radius"):
        datagen.generate("uv", tmp_path / "split", **{**run, "options": {**TINY, "max_radius": 0.4}})


@pytest.mark.skipif(not CAT_HEAD.exists(), reason="shared param meshes not available")
def test_command_line_with_param_meshes(tmp_path, capsys):
    save_mesh(tmp_path / "bumpy.obj", *patch("bumpy", 600))
    p = argparse.ArgumentParser(prog="main.py")
    datagen.add_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["generate", "uv", "--out", str(tmp_path / "set"), "--count", "4", "--seed", "1",
                         "--mesh", str(CAT_HEAD), "--mesh", str(tmp_path / "bumpy.obj"), "--min-radius", "0.5",
                         "--max-radius", "1.0", "--min-faces", "20", "--quiet"])
    assert args.func(args) == 0
    assert "4 computed" in capsys.readouterr().out
    data = Dataset(tmp_path / "set")
    assert [s["label"] for s in data.spec["sources"]] == ["cat_head.obj", "bumpy.obj"]
    assert data.spec["sources"][0]["faces"] == 248
    assert data.spec["params"]["min_radius"] == 0.5 and data.spec["params"]["target_faces"] == 2000
    from_cat = [k for k in data.indices() if data.sample(k)["source"] == "cat_head.obj"]
    assert len(data.indices()) == 4 and from_cat
    for k in from_cat:
        s = data.sample(k)
        assert_disk(s["F"], len(s["V"])) and s["flips"] == 0
    with pytest.raises(SystemExit):
        p.parse_args(["generate", "uv", "--out", "x", "--resolution", "coarse"])


@pytest.mark.parametrize("kwargs, message", [
    ({"options": {"min_radius": 0.4, "max_radius": 0.2}}, "min_radius <= max_radius"),
    ({"options": {"target_faces": 10}}, "target_faces"), ({"options": {"radius": 1.0}}, "unknown option"),
    ({"options": {"points": 0}}, "points"), ({"resolution": "coarse"}, "arap and pose only"),
    # 10**8 points ran out of memory after 20 s
    ({"options": {"points": 10**8}}, r"points must be an integer in \[1, 65536\], got 100000000"),
    ({"options": {"max_projection_folds": 1.5}}, "max_projection_folds must be in"),
    ({"mesh": ["missing.obj"]}, "missing.obj"),
])
def test_bad_uv_options_are_one_line_errors(tmp_path, kwargs, message):
    with pytest.raises(NJFError, match=message) as err:
        datagen.generate("uv", tmp_path / "set", 1, progress=False, **kwargs)
    assert "\n" not in str(err.value)
    with pytest.raises(OptionsError, match="one --mesh"):
        datagen.generate("arap", tmp_path / "a", 1, mesh=["a.obj", "b.obj"], progress=False)


def test_a_run_that_drops_every_sample_says_so(tmp_path, capsys):
    """It exited 0 with "3 computed (3 dropped)", and train then said "no training samples"."""
    save_mesh(tmp_path / "tri.obj", np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    p = argparse.ArgumentParser(prog="main.py")
    datagen.add_parser(p.add_subparsers(dest="command"))
    args = p.parse_args(["generate", "uv", "--out", str(tmp_path / "set"), "--count", "3", "--mesh",
                         str(tmp_path / "tri.obj"), "--quiet"])
    assert args.func(args) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(f"note: {tmp_path / 'set'}: every sample this run computed was dropped "
                                               "(sample 0: patch too small: 1 face within radius ")
    assert err[0].endswith("; see its samples/*.dropped.json")
    from njf.train import train

    with pytest.raises(NJFError, match=r"set: no training samples \(the dataset holds 0; the generator dropped 3 of "
                                       r"its draws: see its samples/\*\.dropped\.json\)$"):
        train(tmp_path / "set", tmp_path / "m.safetensors", {"epochs": 1}, progress=False)


def test_uv_sources_of_the_same_name_keep_apart(tmp_path):
    """Two files named p.obj were both labelled p.obj (a sample's source could not be told), and the same file
    given twice was taken twice."""
    paths = []
    for folder, kind in (("x1", "bumpy"), ("x2", "cap")):
        (tmp_path / folder).mkdir()
        paths.append(str(tmp_path / folder / "p.obj"))
        save_mesh(paths[-1], *patch(kind, 300))
    save_mesh(tmp_path / "q.obj", *patch("saddle", 300))
    sources = datagen.uv_sources([*paths, str(tmp_path / "q.obj")], 2000)
    assert [label for label, _, _ in sources] == [*paths, "q.obj"]
    with pytest.raises(OptionsError, match=r"^generate uv: --mesh \S*x1/\.\./x1/p\.obj is given more than once$"):
        datagen.uv_sources([paths[0], str(tmp_path / "x1" / ".." / "x1" / "p.obj")], 2000)


def test_reader_checks_uv_files(uv_set, tmp_path):
    out = tmp_path / "set"
    shutil.copytree(uv_set[0], out)
    data = Dataset(out)
    k = int(data.indices()[0])
    with pytest.raises(DatasetError, match="wrong shapes"):
        read_uv_sample(sample_path(out, k), (512, 56))
    path = sample_path(out, k)
    path.write_bytes(path.read_bytes()[:-50])
    with pytest.raises(DatasetError, match="corrupt or truncated") as err:
        data.sample(k)
    assert str(path) in str(err.value) and data.manifest()["n_corrupt"] == 1
    spec = json.loads((out / "dataset.json").read_text())
    for bad, message in (({**spec, "z": {"kind": "handles", "handles": [{}]}}, "expected kind 'pointnet'"),
                         ({**spec, "z": {**spec["z"], "features": {"wks": 3}}}, "unknown option"),
                         ({**spec, "sources": [{"label": 1}]}, "sources"),
                         ({k: v for k, v in spec.items() if k != "alignment"},
                          r"dataset\.json: its patches were laid onto the plane another way \(alignment 'before the "
                          r"in-plane sign was fixed'; this version: 'principal axes; x to the positive third moment'\); "
                          r"generate the set again$")):
        (out / "dataset.json").write_text(json.dumps(bad))
        with pytest.raises(DatasetError, match=message):
            Dataset(out)


def _a_copy_and_its_first_sample(uv_set, tmp_path):
    """A copy of ``uv_set``: ``(folder, Dataset, k, sample file, arrays)`` of its first sample."""
    out = tmp_path / "set"
    shutil.copytree(uv_set[0], out)
    data = Dataset(out)
    k = int(data.indices()[0])
    path = sample_path(out, k)
    with np.load(path) as archive:
        return out, data, k, path, {name: archive[name] for name in archive.files}


def test_uv_samples_without_extent_or_beyond_float32_are_refused(uv_set, tmp_path):
    """A patch with all its vertices at one point ended ``eval`` and ``train`` in a ``ZeroDivisionError`` (scaling it
    to unit size, njf.uvmodel.unit_scale); a UV map of 1e300 (finite in float64, not in the float32 training keeps)
    made ``eval --json`` print ``NaN``, and a map collapsed to a point an infinite L2-V. Each is refused when the
    sample is read, naming its file."""
    out, data, k, path, good = _a_copy_and_its_first_sample(uv_set, tmp_path)
    huge = good["UV"].copy()
    huge[0, 0] = 1e300
    for name, value, problem in (("V", np.full_like(good["V"], 0.5), "V with all vertices at one point"),
                                 ("UV", np.zeros_like(good["UV"]), "UV with all vertices at one point"),
                                 ("UV", huge, "UV not finite in float32: values beyond +-3.4e38")):
        np.savez(path, **{**good, name: value})
        with pytest.raises(DatasetError) as err:
            data.sample(k)
        assert str(err.value) == f"{path}: corrupt sample ({problem})"
    np.savez(path, **good)
    assert np.array_equal(data.sample(k)["UV"], good["UV"])


def test_a_patch_that_cannot_be_solved_on_is_named_by_its_sample(uv_set, tmp_path):
    """A patch whose vertices lie on a line has only zero-area triangles: training and evaluation said
    ``mesh: 292 zero-area faces; ...``, naming no file."""
    from njf.evaluate import evaluate
    from njf.train import train

    out, _, _, path, good = _a_copy_and_its_first_sample(uv_set, tmp_path)
    t = np.linspace(0.0, 1.0, len(good["V"]))
    on_a_line = {**good, "V": np.stack([t, 2 * t, 0.5 * t], axis=1)}
    options = {"wks_dim": 8, "n_eigen": 16, "hidden": 32, "layers": 2, "epochs": 1, "val": 0.0}
    np.savez(path, **on_a_line)
    expected = rf"^{path}: corrupt sample \(its patch: \d+ zero-area faces; "
    with pytest.raises(DatasetError, match=expected):
        train(out, tmp_path / "uv.safetensors", options, progress=False)
    assert not (tmp_path / "uv.safetensors").exists()
    np.savez(path, **good)
    model = train(out, tmp_path / "uv.safetensors", options, progress=False).path
    np.savez(path, **on_a_line)
    with pytest.raises(DatasetError, match=expected):
        evaluate(model, out)
