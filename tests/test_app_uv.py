"""UV maps and their inspection (njf.uvmap, app.uvstate, app.uvview), the triangulation swap, recent
files and dropped files: the state without a window, the window under openGL_mock, a click through EGL."""
from __future__ import annotations

import json
import dataclasses
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path
from types import SimpleNamespace

import igl
import numpy as np
import pytest

from app import overlays, recent
from app.options import ViewerOptions
from app.scene import DECIMATED, MAX_SUBDIVIDED, MIN_DECIMATED, SUBDIVIDED, open_scene, retriangulated, triangulations
from app.state import ERROR, WARNING, ViewerState
from app.uvstate import distortion_overlay
from njf import metrics
from njf.errors import MeshError, NJFError, OptionsError
from njf.evaluate import transfer_to
from njf.mesh import load_checked
from njf.operators import MeshOperators, jacobians
from njf.shapes import critter, patch, save_mesh, sphere
from njf.uvdata import slim_uv
from njf.uvmap import UVMap, corner_jacobians, equal_area, read_uv, reference_uv, uv_stats
from test_app_state import EAGER, _one_torch_thread, write_model  # noqa: F401 - the fixture applies here too
from conftest import EGL_WINDOW, module_folder, time_limit

ROOT = Path(__file__).resolve().parents[1]
SPOT = ROOT.parent / "shared" / "meshes" / "deform" / "common-3d-test-models" / "spot.obj"
#: Vertices of the patch whose UV is pushed past a neighbour's, flipping triangles around them.
PLANTED = (40, 120, 200)


def write_uv_obj(path, V, F, UV) -> Path:
    """An OBJ file with one texture coordinate per vertex (``f a/a b/b c/c``), full precision."""
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in V.tolist()] + [f"vt {u!r} {v!r}" for u, v in UV.tolist()]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in F]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


def planted(V, F) -> np.ndarray:
    """SLIM's map of the patch with :data:`PLANTED` vertices pushed 2.5 times the way to a neighbour."""
    UV = slim_uv(V, F)[0]
    for k in PLANTED:
        ring = F[(F == k).any(axis=1)].ravel()
        UV[k] += 2.5 * (UV[ring[ring != k][0]] - UV[k])
    return UV


@pytest.fixture(scope="module")
def small_patch():
    return patch("bumpy", 600, seed=1)


@pytest.fixture(scope="module")
def flipped_file(tmp_path_factory, small_patch):
    """``(path, UV)``: the small patch with a planted-flip map as its texture coordinates."""
    UV = planted(*small_patch)
    return write_uv_obj(tmp_path_factory.mktemp("uv") / "flipped.obj", *small_patch, UV), UV


# ------------------------------------------------------------------ njf.uvmap


def test_read_uv_equals_libigl_and_finds_seams(tmp_path, flipped_file, small_patch):
    if not SPOT.exists():
        pytest.skip(f"{SPOT} not available")
    uv = read_uv(SPOT)
    _, TC, _, F, FTC, _ = igl.readOBJ(str(SPOT))
    np.testing.assert_array_equal(uv.corners, TC[FTC])
    assert uv.seams and uv.corners.shape == (5856, 3, 2)
    path, UV = flipped_file
    uv = read_uv(path)
    assert not uv.seams
    np.testing.assert_array_equal(uv.vertices, UV)  # written with repr: exact
    np.testing.assert_array_equal(uv.corners, UV[small_patch[1]])
    # A quad with relative (negative) indices: fan-triangulated like the geometry, the same corners.
    quad = tmp_path / "quad.obj"
    quad.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 2 0\nvt 2 2\nvt 0 2\nf -4/-4 -3/-3 -2/-2 -1/-1\n")
    np.testing.assert_array_equal(read_uv(quad).corners, [[[0, 0], [2, 0], [2, 2]], [[0, 0], [2, 2], [0, 2]]])


TRIANGLE = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"


@pytest.mark.parametrize("text, expected", [
    ("f 1 2 3\n", "no texture coordinates (no vt lines)"),
    ("vt 0 0\nvt 1 0\nf 1/1 2/2 3/7\n", "face 1 uses texture coordinate 7, but the file has 2"),
    ("v 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\nf 2/2 4 3/3\n",
     "face 2 has a corner without a texture coordinate"),
    ("vt 0 0\nvt 1 0\nvt 0 1\nf 1 2 3\n", "the faces use no texture coordinates"),
    ("vt 0 0\nvt 1\nvt 0 1\nf 1/1 2/2 3/3\n", "texture coordinate 2 has fewer than 2 values"),
    ("vt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/x 3/3\n", "a texture coordinate index is not an integer"),
])
def test_read_uv_refuses_bad_files_with_one_line(tmp_path, text, expected):
    path = tmp_path / "bad.obj"
    path.write_text(TRIANGLE + text)
    with pytest.raises(MeshError) as err:
        read_uv(path)
    assert str(err.value).startswith(str(path)) and expected in str(err.value) and "\n" not in str(err.value)


def test_read_uv_refuses_other_formats_and_missing_files(tmp_path):
    save_mesh(tmp_path / "m.ply", *sphere(1))
    with pytest.raises(MeshError, match="m.ply: texture coordinates are read from OBJ files only"):
        read_uv(tmp_path / "m.ply")
    with pytest.raises(MeshError, match="nowhere.obj: no such file"):
        read_uv(tmp_path / "nowhere.obj")


def test_reference_maps_slim_and_lscm(small_patch):
    V, F = small_patch
    ops = MeshOperators.build(V, F)
    np.testing.assert_array_equal(reference_uv(V, F, "slim"), slim_uv(V, F)[0])
    UV = reference_uv(V, F, "lscm")
    pinned = np.flatnonzero(np.all(np.isin(UV, [0.0, 1.0]), axis=1) & (UV[:, 1] == 0.0))
    assert len(pinned) == 2 and sorted(UV[pinned, 0]) == [0.0, 1.0]  # the two pins, exactly
    J = jacobians(ops.grad2, UV, 2)
    s = metrics.singular_values(J)
    assert not metrics.inverted_2d(J).any()
    assert np.median(s[:, 0] / s[:, 1]) < 1.05  # conformal: nearly equal singular values (measured 1.01)
    with pytest.raises(NJFError, match="sphere: SLIM needs a disk-like mesh, this one has 0 boundary loops"):
        reference_uv(*sphere(1), "slim", name="sphere")
    with pytest.raises(OptionsError, match="unknown UV method 'abf'; valid methods are slim, lscm"):
        reference_uv(V, F, "abf")


def test_stats_equal_njf_metrics_on_planted_flips(small_patch, flipped_file):
    V, F = small_patch
    ops = MeshOperators.build(V, F)
    UV = flipped_file[1]
    J = jacobians(ops.grad2, UV, 2)
    seamed = UVMap(UV[F], None)  # the same map as corners only
    np.testing.assert_allclose(corner_jacobians(ops.grad2, F, seamed.corners), J, atol=1e-12)
    stats = uv_stats(ops, UVMap.from_vertices(F, UV))
    expected = metrics.inverted_2d(J)
    assert stats.flips == expected.sum() >= len(PLANTED)
    np.testing.assert_array_equal(stats.flipped, expected)
    np.testing.assert_allclose(stats.distortion, metrics.distortion(J), rtol=1e-12)
    assert stats.above(10.0) == metrics.distortion_stats(J)["distortion_gt"]
    scaled = equal_area(ops, UVMap.from_vertices(F, 7.0 * UV))
    J2 = corner_jacobians(ops.grad2, F, scaled.corners)
    assert ops.areas @ np.abs(np.linalg.det(J2)) == pytest.approx(ops.areas.sum(), rel=1e-12)
    for s in (1e200, 1e-200):  # overflowed (max distortion inf) and underflowed ("collapses every triangle")
        with np.errstate(over="raise", invalid="raise"):
            np.testing.assert_allclose(equal_area(ops, UVMap.from_vertices(F, s * UV)).corners, scaled.corners,
                                       rtol=1e-12, atol=1e-14)
    with pytest.raises(NJFError, match=r"^p\.obj: the file \(vt\) UV map collapses every triangle \(zero area\)$"):
        equal_area(ops, UVMap.from_vertices(F, 0.0 * UV), "p.obj: the file (vt) UV map")


# ------------------------------------------------------------------ app.uvstate through the state


def test_uv_scene_switches_source_and_compares(flipped_file, small_patch):
    path, UV = flipped_file
    state = ViewerState(open_scene(path, uv="file"), threaded=False)
    assert state.mode == "uv" and state.uv.sources == ("file", "slim", "lscm") and state.frame is None
    state.wait()
    ops = state.scene.mesh.ops
    file_map = state.uv.maps["file"]
    expected = metrics.inverted_2d(jacobians(ops.grad2, UV, 2))
    assert file_map.stats.flips == expected.sum() > 0  # scale-free: measured at equal area, flips unchanged
    state.uv.set_source("slim")
    state.uv.set_compare("lscm")
    state.wait()
    assert set(state.uv.maps) == {"file", "slim", "lscm"}
    assert state.uv.maps["slim"].stats.flips == 0 and state.uv.maps["lscm"].stats.flips == 0
    placed = state.uv.layouts()
    assert list(placed) == ["slim", "lscm"]
    right = state.uv.display[:, 0].max()
    slim_x, lscm_x = placed["slim"].points[:, 0], placed["lscm"].points[:, 0]
    assert right < slim_x.min() < slim_x.max() < lscm_x.min()  # left to right, no overlap
    # Each layout is its map at the surface's area, turned rigidly: same triangle shapes, same total area.
    for source, layout in placed.items():
        e1, e2 = (layout.points[layout.faces[:, k]] - layout.points[layout.faces[:, 0]] for k in (1, 2))
        area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum() / 2
        assert area == pytest.approx(ops.areas.sum(), rel=1e-9), source
    state.uv.set_compare("slim")  # the map shown is no comparison
    assert state.uv.compare is None and state.uv.shown == ["slim"]
    state.uv.set_compare("lscm")
    state.uv.set_source("lscm")  # the compared map shown instead: nothing left to compare
    assert state.uv.compare is None and state.uv.shown == ["lscm"] and list(state.uv.layouts()) == ["lscm"]
    with pytest.raises(ValueError, match="unknown UV source 'model'; this mesh has file, slim, lscm"):
        state.uv.set_source("model")
    state.set_ground_truth(True)  # no ground truth in UV scenes
    assert not state.show_ground_truth
    state.close()


def test_save_mesh_writes_the_shown_uv_map_as_texture_coordinates(flipped_file, small_patch, tmp_path):
    """A UV scene's "Save mesh": the mesh with the shown map as its vt, exactly (the file's own scale, not the
    equal-area one it is measured at); the geometry as the file holds it."""
    path, UV = flipped_file
    state = ViewerState(open_scene(path, uv="file"), threaded=False)
    state.wait()
    [written] = state.save_mesh(str(tmp_path))
    assert written.name == "flipped.obj-file-0001.obj"
    np.testing.assert_array_equal(read_uv(written).vertices, UV)
    np.testing.assert_array_equal(load_checked(written)[0], small_patch[0])
    state.uv.set_source("slim")
    with pytest.raises(NJFError, match="^the slim UV map is not computed yet; save it when it is shown$"):
        state.save_mesh(str(tmp_path))
    state.wait()
    np.testing.assert_array_equal(read_uv(state.save_mesh(str(tmp_path))[0]).vertices,
                                  state.uv.maps["slim"].uv.vertices)
    with pytest.raises(NJFError, match=r"^a UV map is written as the texture coordinates of an \.obj, not a \.ply$"):
        state.save_mesh(str(tmp_path), "ply")
    state.close()


def test_selecting_a_face_gives_its_triangle_in_every_view(flipped_file):
    state = ViewerState(open_scene(flipped_file[0], uv="file"), threaded=False)
    state.uv.set_compare("slim")
    state.wait()
    face = int(np.flatnonzero(state.uv.maps["file"].stats.flipped)[0])
    state.uv.select_face(face)
    h = state.uv.highlight()
    F, placed = state.scene.mesh.F, state.uv.layouts()
    np.testing.assert_array_equal(h.surface, state.uv.display[F[face]])
    for source in ("file", "slim"):
        np.testing.assert_array_equal(h.layouts[source], placed[source].points[placed[source].faces[face]])
        # the layout triangle is the map's triangle up to a similarity: edge length ratios agree
        corners = state.uv.maps[source].uv.corners[face]
        ratio = np.linalg.norm(np.diff(h.layouts[source][[0, 1, 2, 0], :2], axis=0), axis=1) / \
            np.linalg.norm(np.diff(corners[[0, 1, 2, 0]], axis=0), axis=1)
        np.testing.assert_allclose(ratio, ratio[0], rtol=1e-9)
    assert h.flipped == {"file": True, "slim": False}
    assert h.distortion["file"] == state.uv.maps["file"].stats.distortion[face]
    for face in (len(F), -1):
        with pytest.raises(IndexError, match=f"^no face {face}; the mesh has {len(F)}$"):
            state.uv.select_face(face)
    state.uv.select_face(None)
    assert state.uv.highlight() is None
    state.close()


def test_large_meshes_compute_slim_in_a_child_process(monkeypatch, flipped_file):
    """libigl holds the GIL during SLIM: a threaded state computes it in a child process, with the same result."""
    from app import uvstate

    monkeypatch.setattr(uvstate, "CHILD_FACES", 0)
    state = ViewerState(open_scene(flipped_file[0], uv="slim"), threaded=True)
    assert state.uv._child is not None
    assert state.wait(120)
    mesh = state.scene.mesh
    np.testing.assert_array_equal(state.uv.maps["slim"].uv.vertices, reference_uv(mesh.V, mesh.F, "slim"))
    state.close()


def test_uv_distortion_uses_the_overlay_colormap_and_range(flipped_file):
    state = ViewerState(open_scene(flipped_file[0], uv="lscm"), threaded=False)
    state.wait()
    shown, mesh = state.uv.maps["lscm"], state.scene.mesh
    drawn = distortion_overlay(shown, 7.0)
    reference = overlays.distortion(mesh, mesh.V, 7.0)
    assert (drawn.cmap, drawn.vminmax, drawn.defined_on) == (reference.cmap, reference.vminmax, reference.defined_on)
    J = jacobians(mesh.ops.grad2, shown.uv.vertices, 2)
    np.testing.assert_allclose(drawn.values, metrics.distortion(J), rtol=1e-12)
    lscm = reference_uv(mesh.V, mesh.F, "lscm")  # LSCM's own scale, measured at the surface's area
    np.testing.assert_allclose(shown.uv.vertices, equal_area(mesh.ops, UVMap.from_vertices(mesh.F, lscm)).vertices)
    state.close()


def test_uv_scene_problems_are_one_line(tmp_path, small_patch, files_models):
    save_mesh(tmp_path / "plain.obj", *small_patch)
    with pytest.raises(MeshError, match="plain.obj: no texture coordinates"):
        open_scene(tmp_path / "plain.obj", uv="file")
    with pytest.raises(NJFError, match="a handles model deforms meshes; UV inspection"):
        open_scene(tmp_path / "plain.obj", files_models["handles"], uv="slim")
    with pytest.raises(NJFError, match="unknown UV map 'abf'"):
        open_scene(tmp_path / "plain.obj", uv="abf")
    V, F = sphere(1)
    save_mesh(tmp_path / "ball.obj", V, F)
    # A closed mesh asked for SLIM or LSCM first is refused, as a UV model and a file without vt are (it opened a
    # scene with nothing to show but its panel's error line)
    for method in ("slim", "lscm"):
        with pytest.raises(NJFError, match=rf"^{re.escape(str(tmp_path))}/ball.obj: {method.upper()} needs a disk-like mesh, "
                                            r"this one has 0 boundary loops, Euler characteristic 2$"):
            open_scene(tmp_path / "ball.obj", uv=method)
    # a closed mesh with texture coordinates (an atlas) opens; SLIM and LSCM say in the panel why they cannot run
    (tmp_path / "ball.obj").write_text("".join(f"v {x} {y} {z}\nvt {x} {y}\n" for x, y, z in V)
                                       + "".join(f"f {a}/{a} {b}/{b} {c}/{c}\n" for a, b, c in F + 1))
    state = ViewerState(open_scene(tmp_path / "ball.obj", uv="file"), threaded=False)
    state.uv.set_source("slim")
    state.wait()
    assert "ball.obj: SLIM needs a disk-like mesh" in state.uv.errors["slim"]
    assert state.messages[-1].level == ERROR and "\n" not in state.messages[-1].text
    state.uv.set_source("lscm")
    state.wait()  # asked once per source, never again
    assert set(state.uv.errors) == {"slim", "lscm"} and state.uv_worker.submitted == 2
    with pytest.raises(NJFError) as failed:  # said "not computed yet; save it when it is shown": it never will be
        state.save_mesh(str(tmp_path))
    assert str(failed.value) == f"no lscm UV map to save: {state.uv.errors['lscm']}"
    state.close()


def test_a_repaired_file_keeps_the_texture_coordinates_of_its_kept_faces(tmp_path, flipped_file, small_patch):
    V, F = small_patch
    path = tmp_path / "twice.obj"
    path.write_text(Path(flipped_file[0]).read_text() + "f 1/1 2/2 3/3\nf 1/1 2/2 3/3\n")  # face 1 twice more
    with pytest.raises(MeshError, match=r'rerun with --repair \(in the Open panel: "repair mesh problems"\) to drop them'):
        open_scene(path, uv="file")
    scene = open_scene(path, uv="file", repair=True)
    assert scene.notes[0] == "twice.obj: repaired: dropped 2 duplicate faces"
    np.testing.assert_array_equal(scene.uv.file.corners, flipped_file[1][F])
    np.testing.assert_array_equal(scene.uv.file.vertices, flipped_file[1])


class _StubPredictor:
    """Stands in for ``njf.uvmodel.UVPredictor`` (the lead's module): SLIM's map, scaled by 1.1."""

    def __init__(self, model, description, V, F, name):
        assert description["z"]["kind"] == "pointnet" and "p.obj" in name  # errors name the file
        self.V, self.F, self.name = V, F, name

    def predict(self):
        return 1.1 * slim_uv(self.V, self.F)[0]


def test_uv_model_scene_compares_the_prediction_with_slim(tmp_path, monkeypatch, small_patch):
    import types

    from njf.checkpoint import describe, save_model
    from njf.features import FeatureOptions
    from njf.model import NJF, JacobianMLP

    model = NJF(JacobianMLP(FeatureOptions().dim, 4))
    z = {"kind": "pointnet", "points": 64, "features": dataclasses.asdict(FeatureOptions(wks_dim=0))}
    save_model(tmp_path / "uv.safetensors", model, describe(model, FeatureOptions(), z=z))
    save_mesh(tmp_path / "p.obj", *small_patch)
    with pytest.raises(NJFError, match="needs a disk-like mesh to parameterize: open a mesh file with it"):
        open_scene(model_path=tmp_path / "uv.safetensors")
    monkeypatch.setitem(sys.modules, "njf.uvmodel", types.SimpleNamespace(UVPredictor=_StubPredictor))
    scene = open_scene(tmp_path / "p.obj", tmp_path / "uv.safetensors")
    assert scene.mode == "uv" and scene.label == "uv.safetensors on p.obj: UV inspection"
    state = ViewerState(scene, threaded=False)
    assert state.uv.sources == ("slim", "lscm", "model") and state.uv.source == "model"
    state.uv.set_compare("slim")
    state.wait()
    model_map, slim = state.uv.maps["model"], state.uv.maps["slim"]
    np.testing.assert_allclose(model_map.uv.vertices, 1.1 * slim.uv.vertices)  # its own scale is kept
    np.testing.assert_allclose(model_map.stats.distortion, np.maximum(
        1.1 * metrics.singular_values(slim.stats.jacobians)[:, 0], 1 / (1.1 * metrics.singular_values(
            slim.stats.jacobians)[:, 1])), rtol=1e-9)
    assert model_map.stats.flips == slim.stats.flips == 0
    state.close()
    again = retriangulated(scene, SUBDIVIDED)  # the same UV model, showing its map first again
    assert again.model_path == scene.model_path and again.uv.initial == "model" and again.uv.model is not None
    assert again.label == "uv.safetensors on p.obj, subdivided: UV inspection"


def test_a_trained_uv_model_is_shown_as_njf_uvmodel_predicts(tmp_path, monkeypatch):
    """A tiny UV model trained as tests/test_uvmodel.py trains one, opened on one of its patches (moved in space)."""
    from njf import datagen
    from njf.checkpoint import load_model
    from njf.dataset import Dataset
    from njf.train import train
    from njf.uvmodel import UVPredictor
    from test_uvmodel import FAST, TINY

    datagen.generate("uv", tmp_path / "set", 8, seed=5, options=TINY, progress=False)
    path = train(tmp_path / "set", tmp_path / "uv.safetensors", FAST, progress=False).path
    sample = Dataset(tmp_path / "set").sample(0)
    V, F = sample["V"] @ np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]) + 2.0, sample["F"]
    save_mesh(tmp_path / "patch.obj", V, F)
    state = ViewerState(open_scene(tmp_path / "patch.obj", path), threaded=False)
    state.uv.set_compare("slim")
    state.wait()
    model, desc, _ = load_model(path)
    shown = state.uv.maps["model"]
    expected = UVPredictor(model, desc, V, F).predict()
    np.testing.assert_allclose(shown.uv.vertices, expected, atol=1e-6 * np.ptp(expected))  # float32 network
    J = jacobians(state.scene.mesh.ops.grad2, shown.uv.vertices, 2)
    assert shown.stats.flips == metrics.inverted_2d(J).sum()
    assert state.uv.maps["slim"].stats.flips == 0
    state.close()


# ------------------------------------------------------------------ triangulation swap


@pytest.fixture(scope="module")
def files_models(tmp_path_factory):
    with module_folder(tmp_path_factory, "uvmodels") as root:
        write_model(root / "handles.safetensors", *critter("coarse"))
    return {"handles": root / "handles.safetensors"}


def test_triangulations_offered(small_patch, tmp_path):
    scene = open_scene(resolution="coarse", inference=EAGER)
    assert triangulations(scene) == ("critter (medium)", "critter (fine)", DECIMATED, SUBDIVIDED)
    save_mesh(tmp_path / "p.obj", *small_patch)
    assert triangulations(open_scene(tmp_path / "p.obj", uv="slim")) == (SUBDIVIDED,)  # 600 faces: no 150
    with pytest.raises(NJFError, match="cannot swap this mesh for 'critter \\(huge\\)'; offered: critter"):
        retriangulated(scene, "critter (huge)")

    def offered(faces):  # only the triangle count and the resolution decide
        return triangulations(dataclasses.replace(scene, mesh=SimpleNamespace(ops=SimpleNamespace(n_faces=faces)),
                                                  resolution=None))

    assert offered(4 * MIN_DECIMATED) == offered(MAX_SUBDIVIDED // 4) == (DECIMATED, SUBDIVIDED)  # both bounds in
    assert offered(4 * MIN_DECIMATED - 1) == (SUBDIVIDED,) and offered(MAX_SUBDIVIDED // 4 + 1) == (DECIMATED,)


def _agreement(old_scene, X_old, new_scene, X_new) -> tuple[float, float]:
    """Mean and max distance of the new prediction from the old one carried over by closest point, per diagonal."""
    transfer = transfer_to(old_scene.mesh.V, old_scene.mesh.F, new_scene.mesh.V, "new")
    err = np.linalg.norm(transfer.values(X_old) - X_new, axis=1) / old_scene.diagonal
    return float(err.mean()), float(err.max())


#: Swaps of the coarse critter: agreement bounds (mean, max, per diagonal) of the shipped model's maps; measured
#: mean/max 0.17%/1.5% (medium, 20K faces), 0.10%/0.38% (subdivided, 12K), 0.37%/2.1% (decimated, 754).
SWAPS = {"critter (medium)": (0.004, 0.03), SUBDIVIDED: (0.003, 0.01), DECIMATED: (0.008, 0.04)}


@pytest.mark.parametrize("choice", list(SWAPS))
def test_swap_keeps_the_handles_and_the_prediction(choice):
    """The shipped ARAP model (trained on the coarse critter) with two handles moved (mean displacement 3.9%
    of the diagonal), swapped to another triangulation: the targets, selection and undo history carry over
    and the new prediction agrees with the old one carried over by closest point."""
    from app.cli import DEFAULT_MODEL

    state = ViewerState(open_scene(model_path=DEFAULT_MODEL, resolution="coarse", inference=EAGER), threaded=False)
    state.move_handle(4, [0.05, 0.12, 0.0])
    state.move_handle(5, [-0.08, 0.06, 0.02])
    state.wait()
    old_scene, X_old, targets = state.scene, state.frame.X, state.targets.copy()
    state.retriangulate(choice)
    state.wait()
    new = state.scene
    assert new is not old_scene and state.messages[-1].text == f"opened {new.label}"
    if choice == "critter (medium)":
        assert new.resolution == "medium" and new.mesh.ops.n_faces > 15_000
    else:
        assert new.label == f"model.safetensors on the critter (coarse), {choice.split(' (')[0]}"
        ratio = new.mesh.ops.n_faces / old_scene.mesh.ops.n_faces
        assert ratio == pytest.approx(4.0 if choice == SUBDIVIDED else 0.25, rel=0.01)
    np.testing.assert_array_equal(state.targets, targets)
    np.testing.assert_array_equal(state.frame.z, targets.ravel())
    assert state.selected == 5 and state.can_undo
    moved = np.linalg.norm(X_old - old_scene.mesh.V, axis=1).mean() / old_scene.diagonal
    mean, worst = _agreement(old_scene, X_old, new, state.frame.X)
    assert moved > 0.03 and mean < SWAPS[choice][0] and worst < SWAPS[choice][1], (moved, mean, worst)
    state.undo()
    np.testing.assert_array_equal(state.targets[5], old_scene.handles[5].rest)  # undo reaches across the swap
    state.close()


def test_a_drag_open_across_a_swap_stays_one_undo_step_and_the_ground_truth_follows_the_kept_handles():
    """A drag still open when the new triangulation arrives: releasing it records one step (the redo branch
    is dropped), and the ground truth shown is solved for the kept targets, not for the rest pose."""
    from app.cli import DEFAULT_MODEL

    state = ViewerState(open_scene(model_path=DEFAULT_MODEL, resolution="coarse", inference=EAGER), threaded=False)
    state.move_handle(0, [0.05, 0.0, 0.0])
    state.move_handle(2, [0.0, 0.03, 0.0])
    state.undo()
    before_drag = state.targets.copy()
    assert state.can_redo
    state.begin_drag(1)
    state.drag_by([0.0, 0.05, 0.0])
    state.retriangulate(DECIMATED)
    state.wait()
    assert state.in_gesture and state.scene.label.endswith("decimated")
    state.end_drag()
    assert not state.can_redo
    state.undo()
    np.testing.assert_array_equal(state.targets, before_drag)
    state.redo()
    state.set_ground_truth(True)
    state.retriangulate(SUBDIVIDED)
    state.wait()
    assert state.ground_truth is not None and not np.array_equal(state.targets.ravel(), state.scene.rest_code())
    np.testing.assert_array_equal(state.ground_truth.z, state.targets.ravel())
    state.close()


def test_a_swap_during_a_drag_solves_no_ground_truth_until_the_release(files_models):
    """Threaded: the new scene asks for the ground truth of its rest pose before the kept drag is put back; that
    solve is cancelled (the drag's handles are solved for on release, the rest pose never)."""
    state = ViewerState(open_scene(model_path=files_models["handles"], inference=EAGER),
                        ViewerOptions(compile=False), threaded=True)
    state.begin_drag(4)
    state.drag_by([0.0, 0.05, 0.0])
    state.set_ground_truth(True)  # nothing solved while dragging
    state.retriangulate(DECIMATED)
    assert state.loading_worker.wait(60)
    state.poll()
    assert state.scene.label.endswith("decimated") and state.in_gesture
    assert state.ground_truth_worker.wait(60)
    state.poll()
    assert state.ground_truth is None
    state.end_drag()
    assert state.wait(60)
    np.testing.assert_array_equal(state.ground_truth.z, state.targets.ravel())
    assert state.ground_truth_current and state.targets[4, 1] == state.scene.handles[4].rest[1] + 0.05
    state.close()


def test_a_files_map_swapped_to_another_triangulation_shows_slim(flipped_file):
    """The file's texture coordinates belong to its own triangles: the new mesh has none to show."""
    scene = open_scene(flipped_file[0], uv="file")
    again = retriangulated(scene, SUBDIVIDED)
    assert again.mesh.ops.n_faces == 4 * scene.mesh.ops.n_faces and again.uv.file is None
    assert again.label == "flipped.obj, subdivided: UV inspection" and again.notes == ()
    state = ViewerState(again, threaded=False)
    assert state.uv.sources == ("slim", "lscm") and state.uv.source == "slim"
    state.close()


def test_uv_maps_of_the_previous_mesh_are_dropped(flipped_file, tmp_path):
    """A map computed but not yet taken when another mesh opens belongs to the old mesh."""
    state = ViewerState(open_scene(flipped_file[0], uv="slim"), threaded=False)
    state.poll()  # SLIM of the first mesh computed, taken at the next poll
    save_mesh(tmp_path / "other.obj", *patch("cap", 200))
    state.open_path(str(tmp_path / "other.obj"))
    state.wait()
    mesh = state.scene.mesh
    assert state.scene.label == "other.obj: UV inspection" and list(state.uv.maps) == ["slim"]
    np.testing.assert_array_equal(state.uv.maps["slim"].uv.vertices, reference_uv(mesh.V, mesh.F, "slim"))
    state.close()


# ------------------------------------------------------------------ recent files, dropped files


def test_recent_files_persist_and_a_corrupt_list_is_ignored(tmp_path, monkeypatch, flipped_file):
    monkeypatch.setenv("NJF_CONFIG_DIR", str(tmp_path / "config"))
    path = recent.default_path()
    assert path == tmp_path / "config" / "recent.json"
    scene = open_scene(flipped_file[0], uv="slim")
    state = ViewerState(scene, ViewerOptions(recent=2), threaded=False, recent_file=path)
    assert json.loads(path.read_text())["files"] == [str(Path(flipped_file[0]).resolve())]
    other = tmp_path / "other.obj"
    save_mesh(other, *patch("cap", 200))
    state.open_path(str(other))
    state.wait()
    assert state.scene.mode == "uv"  # a mesh opened in a UV scene is inspected too
    expected = [str(other.resolve()), str(Path(flipped_file[0]).resolve())]
    assert state.recent == expected and recent.load(path) == (expected, None)
    state.close()
    again = ViewerState(scene, ViewerOptions(recent=2), threaded=False, recent_file=path)
    assert again.recent == [expected[1], expected[0]]  # read back, then the scene opened goes first
    again.close()
    recent.save(path, [str(tmp_path / f"{k}.obj") for k in range(3)])  # kept by a longer list
    again = ViewerState(scene, ViewerOptions(recent=2), threaded=False, recent_file=path)
    assert again.recent == recent.load(path)[0] == [expected[1], str(tmp_path / "0.obj")]
    again.close()
    for text in ("{not json", '{"format": "njf-viewer-recent", "files": [1, 2]}', "[]", "[" * 100_000):
        path.write_text(text)
        broken = ViewerState(scene, threaded=False, recent_file=path)
        assert broken.messages[0].level == WARNING and "recent files: ignored" in broken.messages[0].text
        assert broken.recent == [expected[1]] and recent.load(path) == ([expected[1]], None)  # rewritten whole
        broken.close()
    assert not list(path.parent.glob(".recent.json.*"))  # no temporary file left behind
    path.unlink()
    os.mkfifo(path)  # read_text() blocked here forever, before the window opened
    with time_limit(10):
        assert recent.load(path) == ([], f"recent files: ignored {path} (not a regular file (a named pipe)); "
                                         "a new list starts")


def test_the_open_choice_is_honoured_in_uv_scenes(tmp_path, flipped_file):
    """In a UV model's scene "open as: deformation" opened a UV scene and "UV inspection (SLIM)" dropped the model;
    in a scene showing a file's map, a mesh without texture coordinates (opened or dropped) was refused."""
    model = ROOT / "presets" / "uv-patches" / "model.safetensors"
    other = tmp_path / "other.obj"
    save_mesh(other, *patch("cap", 200))
    state = ViewerState(open_scene(flipped_file[0], model_path=model), threaded=False)
    assert state.uv.source == "model"
    state.open_path(str(other), uv="slim")
    state.wait()
    assert state.scene.model_path == str(model) and state.uv.source == "slim" and "model" in state.uv.sources
    save_mesh(tmp_path / "critter.obj", *critter("coarse"))
    state.open_path(str(tmp_path / "critter.obj"), uv="deformation")  # no UV model on a deformation scene
    state.wait()
    assert state.scene.mode == "handles" and state.scene.model_path is None and state.uv is None
    state.close()
    state = ViewerState(open_scene(flipped_file[0], uv="file"), threaded=False)
    state.open_dropped([str(other)])
    state.wait()
    assert state.scene.label == "other.obj: UV inspection" and state.uv.source == "slim"
    assert [m.text for m in state.messages if m.level == WARNING] == [
        "other.obj: no texture coordinates to show; showing SLIM's map"]
    state.open_path(str(flipped_file[0]))  # a file with texture coordinates shows them again
    state.wait()
    assert state.uv.source == "slim"  # like the scene now: SLIM is what it shows
    state.open_path(str(flipped_file[0]), uv="file")
    state.wait()
    assert state.uv.source == "file"
    state.close()


def test_dropped_files_open_a_model_on_a_mesh(tmp_path, files_models):
    state = ViewerState(open_scene(resolution="coarse", inference=EAGER), threaded=False)
    save_mesh(tmp_path / "other.obj", *critter(target_faces=4000))
    state.open_dropped([str(tmp_path / "other.obj"), str(files_models["handles"])])
    state.wait()
    assert state.scene.label == "handles.safetensors on other.obj" and not state.scene.untrained
    state.open_dropped([str(tmp_path / "a.obj"), str(tmp_path / "b.obj")])
    assert state.messages[-1].level == WARNING and "2 files dropped" in state.messages[-1].text
    state.close()


def test_view_command_takes_uv():
    import argparse

    from app.cli import add_parser

    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    assert parser.parse_args(["view", "--mesh", "p.obj", "--uv", "lscm"]).uv == "lscm"
    assert parser.parse_args(["view", "--mesh", "p.obj"]).uv is None


# ------------------------------------------------------------------ the window


def test_render_draws_a_folded_layouts_flips_in_front(flipped_file, small_patch):
    """A folded layout overlaps itself in one plane: render's flipped and unflipped triangles z-fought in stripes.
    The flipped ones are drawn again, just in front, with their own colours (the viewer lifts them too)."""
    ps = pytest.importorskip("polyscope")
    from app import render, viewer
    from app.preset import MeshSource, Method, Preset

    viewer.init("openGL_mock")
    V, F = small_patch
    UV = flipped_file[1]
    layout = np.concatenate([UV, np.zeros((len(UV), 1))], axis=1)
    flipped = np.flatnonzero(metrics.inverted_2d(jacobians(MeshOperators.build(V, F).grad2, UV, 2)))
    assert len(flipped) >= len(PLANTED)
    method = Method("njf", "NJF", Path("m.safetensors"))
    for overlay in (None, overlays.Overlay("inverted", np.arange(len(F), dtype=float), "faces", (0, 1), "reds", ""),
                    overlays.Overlay("vertex error", np.arange(len(V), dtype=float), "vertices", (0, 1), "reds", "")):
        render._draw(render.Shape(method, "default", V, F, overlay, UV, layout),
                     Preset(MeshSource(critter="medium"), ()))
        drawn = ps.get_surface_mesh(render.LAYOUT_FLIPPED)
        assert drawn.n_faces() == len(flipped) and drawn.n_vertices() == 3 * len(flipped)
    ps.remove_all_structures()


def test_uv_scene_in_the_window_mock(flipped_file, monkeypatch):
    ps = pytest.importorskip("polyscope")
    from app import viewer, uvview

    viewer.init("openGL_mock")
    ps.set_frame_tick_limit_fps_mode("ignore_limits")
    grounds, set_ground = [], ps.set_ground_plane_mode
    monkeypatch.setattr(ps, "set_ground_plane_mode", lambda mode: (grounds.append(mode), set_ground(mode)))
    checkers, add_checker = [], ps.SurfaceMesh.add_parameterization_quantity

    def record(mesh, name, values, **kw):
        checkers.append((mesh.get_name(), np.array(values)))
        return add_checker(mesh, name, values, **kw)

    monkeypatch.setattr(ps.SurfaceMesh, "add_parameterization_quantity", record)
    scalars, add_scalar = {}, ps.SurfaceMesh.add_scalar_quantity

    def record_scalar(mesh, name, values, **kw):
        scalars[mesh.get_name()] = np.array(values)
        return add_scalar(mesh, name, values, **kw)

    monkeypatch.setattr(ps.SurfaceMesh, "add_scalar_quantity", record_scalar)
    state = ViewerState(open_scene(flipped_file[0], uv="file"), ViewerOptions(shadow_faces=500), threaded=False)
    v = viewer.Viewer(state)
    ps.set_user_callback(v.callback)
    try:
        for _ in range(3):
            ps.frame_tick()
        state.wait()
        ps.frame_tick()
        assert grounds == ["none"]  # 600 triangles, above shadow_faces
        flips = state.uv.maps["file"].stats.flips
        layout = uvview.layout_name("file")
        assert ps.has_surface_mesh(uvview.SURFACE) and ps.has_surface_mesh(layout)
        assert ps.get_surface_mesh(uvview.SURFACE + uvview.FLIPPED).n_faces() == flips
        assert ps.get_surface_mesh(layout + uvview.FLIPPED).n_faces() == flips
        state.uv.set_compare("slim")
        state.wait()
        ps.frame_tick()
        assert ps.has_surface_mesh(uvview.layout_name("slim"))
        assert not ps.has_surface_mesh(uvview.layout_name("slim") + uvview.FLIPPED)  # SLIM flips nothing
        # the mesh and each layout carry their map's checkerboard (a layout used to be plain grey)
        shown = {name: values for name, values in checkers}
        assert set(shown) == {uvview.SURFACE, layout, uvview.layout_name("slim")}
        np.testing.assert_array_equal(shown[layout], shown[uvview.SURFACE])
        np.testing.assert_array_equal(shown[uvview.layout_name("slim")],
                                      state.uv.maps["slim"].uv.corners.reshape(-1, 2))
        # coloured by distortion, the mesh and each layout carry their own map's values (drawn as zeros, it passed)
        state.uv.set_style("distortion")
        ps.frame_tick()
        threshold = state.options.distortion_threshold
        expected = {uvview.SURFACE: "file", layout: "file", uvview.layout_name("slim"): "slim"}
        assert set(scalars) == set(expected)
        for name, source in expected.items():
            values = distortion_overlay(state.uv.maps[source], threshold).values
            assert np.ptp(values) > 0
            np.testing.assert_array_equal(scalars[name], values)
        state.uv.set_style("checker")
        ps.frame_tick()
        state.uv.select_face(7)
        ps.frame_tick()
        for name in (uvview.SURFACE, layout, uvview.layout_name("slim")):
            assert ps.get_surface_mesh(name + uvview.SELECTED).n_faces() == 1
        v.files_dropped([str(flipped_file[0]), "x.obj", "y.obj"])  # what polyscope's drop callback calls
        assert "3 files dropped" in state.messages[-1].text
    finally:
        ps.clear_user_callback()
        ps.remove_all_structures()
        state.close()


EGL_CLICK = EGL_WINDOW + textwrap.dedent("""
    from app import uvview
    from app.scene import open_scene
    from app.state import ViewerState

    state = ViewerState(open_scene(sys.argv[1], uv="file"), threaded=False)
    v = viewer.Viewer(state)
    ps.set_user_callback(v.callback)
    ps.frame_tick()
    state.wait()
    ps.frame_tick()
    hits = missed = 0  # every click on a view picks a triangle (near a corner it picked the vertex or corner)
    for x in range(300, 980, 11):
        for y in range(150, 650, 11):
            r = ps.pick(screen_coords=(x, y))
            if r.is_hit:
                hits, missed = hits + 1, missed + (v._uv.pick(x, y) is None)
    assert hits > 300 and missed == 0, (hits, missed)
    F = state.scene.mesh.F
    layout = state.uv.layouts()["file"]
    areas = np.abs(np.cross(*(layout.points[layout.faces[:, k]] - layout.points[layout.faces[:, 0]]
                              for k in (1, 2)))[:, 2])
    face = int(np.argsort(areas)[-len(F) // 3])  # a well-sized triangle, away from the planted flips
    (x, y), = viewer.camera().project(layout.points[layout.faces[face]].mean(axis=0))[0]
    io = psim.GetIO()
    io.AddMousePosEvent(x, y); ps.frame_tick()
    io.AddMouseButtonEvent(0, True); ps.frame_tick()
    io.AddMouseButtonEvent(0, False); ps.frame_tick()
    ps.frame_tick()
    assert state.uv.selected == face, (state.uv.selected, face)
    buffer = ps.get_surface_mesh(uvview.SURFACE + uvview.SELECTED).get_buffer("vertexPositions")
    drawn = np.array([buffer.get_value(i).as_tuple() for i in range(buffer.size())])
    lift = np.linalg.norm(drawn - state.uv.display[F[face]], axis=1)
    assert lift.max() < 0.01, lift  # the 3D view highlights the same triangle, just above the surface
    P = layout.points[layout.faces]
    signed = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])[:, 2]
    flipped = np.flatnonzero(signed < 0)
    flip = int(flipped[np.argmax(-signed[flipped])])  # the largest flipped triangle of the layout
    points = viewer.camera().project(np.stack([P[face].mean(axis=0), P[flip].mean(axis=0)]))[0]
    print("PIXELS", *np.round(points).astype(int).ravel())
    ps.screenshot(sys.argv[2], transparent_bg=False, include_UI=True)
    state.close()
""")


def test_egl_click_in_the_layout_selects_the_triangle_in_the_mesh(tmp_path, flipped_file):
    out = tmp_path / "uv.png"
    run = subprocess.run([sys.executable, "-c", EGL_CLICK, str(flipped_file[0]), str(out)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120,
                         env={**os.environ, "NJF_CACHE_DIR": str(tmp_path / "cache")})
    if run.returncode == 77:
        pytest.skip(f"EGL unavailable: {run.stdout.strip()[-200:]}")
    assert run.returncode == 0, run.stderr[-2000:]
    from PIL import Image

    pixels = np.asarray(Image.open(out).convert("RGB"), dtype=np.float64)
    assert pixels.shape == (800, 1280, 3) and pixels.std() > 10
    orange = (pixels[:, :, 0] > 200) & (np.abs(pixels[:, :, 1] - 140) < 40) & (pixels[:, :, 2] < 60)
    assert orange.sum() > 20  # the selection markers are drawn
    # Solid, not blended into the checkerboard: polyscope's "simple" transparency mode drew the selected triangle as
    # (196, 137, 90), brownish, and a flipped one as (171, 100, 146), purple; now (201, 154, 59) and (59, 115, 191).
    xs, ys, xf, yf = map(int, next(line for line in run.stdout.splitlines() if line.startswith("PIXELS")).split()[1:])
    r, g, b = pixels[ys, xs]
    assert r > 180 and 100 < g < 180 and b < 75, (r, g, b)
    r, g, b = pixels[yf, xf]
    assert b > r + 80 and b > g + 30, (r, g, b)


# ---------------------------------------------------------------------------
# Degenerate texture coordinates (found by a UV-workflow probe)


def _uv_obj(path: Path, V, F, UV) -> Path:
    """An OBJ of ``(V, F)`` whose corners take the texture coordinates ``UV`` (rows of strings) of their vertex."""
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(V, float).tolist()]
    lines += [f"vt {u} {v}" for u, v in UV] + [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")
    return path


def _signed_areas(UV, F) -> np.ndarray:
    c = np.asarray(UV, float)[F]
    return (c[:, 1, 0] - c[:, 0, 0]) * (c[:, 2, 1] - c[:, 0, 1]) - (c[:, 1, 1] - c[:, 0, 1]) * (c[:, 2, 0] - c[:, 0, 0])


def _file_map(path: Path):
    state = ViewerState(open_scene(path, uv="file"), threaded=False)
    state.wait()
    try:
        return state.uv.maps.get("file"), state.uv.errors.get("file")
    finally:
        state.close()


def test_zero_area_uv_triangles_are_collapsed_not_flipped(tmp_path):
    """SLIM's map with ten vertices moved onto a neighbour: 20 UV triangles of exactly zero area and none negative;
    the viewer counted 11 of them flipped (their det J was +-1e-16 of rounding)."""
    V, F = patch("bumpy", 600, seed=1)
    UV = slim_uv(V, F)[0]
    for k in (40, 120, 200, 30, 60, 90, 150, 250, 280, 10):
        ring = F[(F == k).any(1)].ravel()
        UV[k] = UV[ring[ring != k][0]]
    A = _signed_areas(UV, F)
    assert (A < 0).sum() == 0 and (A == 0).sum() == 20
    shown, _ = _file_map(_uv_obj(tmp_path / "deg.obj", V, F, [(repr(u), repr(v)) for u, v in UV.tolist()]))
    assert shown.stats.flips == 0
    J = np.array([[[1.0, 0.0], [0.0, -1e-17]], [[1.0, 0.0], [0.0, -1e-3]], np.eye(2)])  # noise, a real flip, none
    np.testing.assert_array_equal(metrics.inverted_2d(J), [False, True, False])


def test_a_file_map_on_one_line_collapses_every_triangle(tmp_path):
    """vt (x, x): every UV triangle has zero area, but rounding left 5e-18 of the surface's area, so the map was
    shown, 6e8 times the mesh's size, with "14 flipped, 216 above 10, max distortion inf"."""
    V, F = patch("bumpy", 200, seed=1)
    UV = np.c_[V[:, 0], V[:, 0]]
    assert (_signed_areas(UV, F) == 0).all()
    shown, error = _file_map(_uv_obj(tmp_path / "line.obj", V, F, [(repr(u), repr(v)) for u, v in UV.tolist()]))
    assert shown is None and "the file (vt) UV map collapses every triangle (zero area)" in error


def test_a_far_translated_file_map_is_measured_not_collapsed():
    """The collapse test reads the area of the map scaled to a unit extent about its centroid: scaled by its largest
    coordinate instead, a map translated a million units away would shrink to 1e-12 of its area and read as
    collapsed."""
    V, F = patch("bumpy", 200, seed=1)
    ops = MeshOperators.build(V, F)
    uv = UVMap.from_vertices(F, slim_uv(V, F)[0])
    far = UVMap.from_vertices(F, uv.vertices + 1e6)
    np.testing.assert_allclose(np.ptp(equal_area(ops, far).corners.reshape(-1, 2), axis=0),
                               np.ptp(equal_area(ops, uv).corners.reshape(-1, 2), axis=0), rtol=1e-6)


@pytest.mark.parametrize("bad", ["nan", "inf"])
def test_non_finite_texture_coordinates_are_refused_on_opening(tmp_path, bad):
    """A NaN or infinite vt opened a scene whose map was only the panel's "not finite" (and numpy's warning on
    stderr), where every other broken vt refuses `--uv file` with one line."""
    V, F = patch("bumpy", 200, seed=1)
    UV = [(repr(u), repr(v)) for u, v in V[:, :2].tolist()]
    UV[5] = (bad, UV[5][1])
    path = _uv_obj(tmp_path / "bad.obj", V, F, UV)
    with pytest.raises(MeshError, match=r"bad\.obj: texture coordinate 6 \(used by face \d+\) is not a finite "
                                        r"number$"):
        open_scene(path, uv="file")
