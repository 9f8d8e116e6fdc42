"""Tests for njf.mesh: loading, validation and repair, on real and generated meshes."""
from __future__ import annotations

import ast
import contextlib
import csv
import re
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from njf.errors import MeshError
from njf.mesh import (
    MeshReport,
    RepairReport,
    load_checked,
    load_mesh,
    mesh_hash,
    read_mesh,
    repair_mesh,
    validate_mesh,
)

from conftest import time_limit

MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
needs_meshes = pytest.mark.skipif(not MESHES.is_dir(), reason=f"mesh collection not found at {MESHES}")
MESH_SUFFIXES = (".obj", ".off", ".ply", ".stl", ".glb", ".gltf")


def _manifest() -> list[dict[str, str]]:
    if not MESHES.is_dir():
        return []
    with open(MESHES / "MANIFEST.tsv", newline="") as fh:
        return [row for row in csv.DictReader(fh, delimiter="\t") if row["file"].endswith(MESH_SUFFIXES)]


MANIFEST = _manifest()


def report_of(relpath: str) -> MeshReport:
    """Report of the mesh exactly as stored (no repair)."""
    V, F, n_poly = read_mesh(MESHES / relpath)
    return validate_mesh(V, F, name=Path(relpath).name, non_triangle_faces=n_poly)


def write(tmp_path: Path, name: str, data: bytes | str) -> Path:
    path = tmp_path / name
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


def assert_one_line_error(excinfo, name: str) -> None:
    message = str(excinfo.value)
    assert "\n" not in message and "\r" not in message, message
    assert name in message, message


# ---------------------------------------------------------------------------
# The mesh collection against its manifest


# Where our convention differs from the manifest, and why ours is the intended one:
# - suzanne.obj and degenerated.obj are "orientation_consistent: no" in the manifest
#   but have 0 inconsistent *manifold* edges: their only inconsistency is on
#   non-manifold edges (suzanne's edge 70-138 has 4 faces, each direction used
#   twice; degenerated.obj stores every triangle in both orientations). Edges with
#   more than two faces are counted under nonmanifold_edges, as the API defines.
ORIENTATION_ONLY_ON_NONMANIFOLD_EDGES = {"bad/common-3d-test-models/suzanne.obj",
                                         "bad/libigl-unit-tests/degenerated.obj"}


@needs_meshes
@pytest.mark.parametrize("row", MANIFEST, ids=[row["file"] for row in MANIFEST])
def test_counts_match_manifest(row):
    rep = report_of(row["file"])
    fields = {"V": "n_vertices", "F": "n_faces", "components": "components", "boundary_loops": "boundary_loops",
              "nonmanifold_edges": "nonmanifold_edges", "nonmanifold_vertices": "nonmanifold_vertices",
              "zero_area_faces": "zero_area_faces", "duplicate_faces": "duplicate_faces",
              "unreferenced_vertices": "unreferenced_vertices"}
    for column, attr in fields.items():
        if row[column] != "":  # blank: not computed by the manifest's tool
            assert getattr(rep, attr) == int(row[column]), (column, rep)
    if row["face_degrees"].startswith("{"):
        degrees = ast.literal_eval(row["face_degrees"])
        assert rep.non_triangle_faces == sum(n for k, n in degrees.items() if k != 3)
    if row["file"] in ORIENTATION_ONLY_ON_NONMANIFOLD_EDGES:
        assert rep.inconsistent_orientation == 0 and rep.nonmanifold_edges > 0
    elif row["orientation_consistent"]:
        assert (rep.inconsistent_orientation == 0) == (row["orientation_consistent"] == "yes")
    if row["closed"] == "yes":
        assert rep.boundary_loops == 0


@needs_meshes
def test_named_bad_meshes():
    sliver = report_of("bad/libigl-unit-tests/sliver_tet.ply")
    assert (sliver.n_vertices, sliver.n_faces, sliver.unreferenced_vertices) == (5009, 4, 5005)
    assert sliver.problems() == ["5005 unreferenced vertices"]

    degenerated = report_of("bad/libigl-unit-tests/degenerated.obj")
    assert (degenerated.duplicate_faces, degenerated.nonmanifold_edges) == (12, 6)

    teapot = report_of("bad/common-3d-test-models/teapot.obj")
    assert (teapot.components, teapot.nonmanifold_vertices, teapot.boundary_loops) == (19, 38, 10)

    fused = report_of("bad/cgal/fused_vertices.off")
    assert (fused.zero_area_faces, fused.nonmanifold_vertices, fused.components) == (7, 5, 2)

    vierbein = report_of("bad/geometry-central/triple_vierbein.obj")
    assert vierbein.nonmanifold_edges == 20

    suzanne = report_of("bad/common-3d-test-models/suzanne.obj")
    assert (suzanne.non_triangle_faces, suzanne.n_faces, suzanne.duplicate_faces) == (468, 968, 1)
    assert "468 non-triangle faces (fan-triangulated)" in suzanne.problems()

    soup = report_of("bad/trimesh/soup.stl")
    assert (soup.n_vertices, soup.n_faces, soup.components) == (300, 100, 100)
    assert soup.ok  # separate triangles are not a problem, just 100 components
    assert "merged" not in soup.summary()  # no two of its 300 corners coincide: nothing was merged


@needs_meshes
def test_igea_tristrips_load_via_igl_fallback():
    path = MESHES / "bad/common-3d-test-models/igea.ply"
    start = time.perf_counter()
    V, F = load_mesh(path)
    assert time.perf_counter() - start < 5
    assert V.shape == (134345, 3) and F.shape == (268686, 3)
    rep = validate_mesh(V, F, "igea.ply")
    assert rep.ok and rep.components == 1 and rep.boundary_loops == 0


@needs_meshes
def test_horse_inward_normals_are_consistent():
    V, F, rep, repaired = load_checked(MESHES / "bad/common-3d-test-models/horse.ply")
    assert rep.ok and rep.boundary_loops == 0 and repaired is None
    signed_volume = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6
    assert signed_volume < 0  # every face flipped the same way: consistent, just inward


@needs_meshes
@pytest.mark.parametrize("path", sorted((MESHES / "deform").rglob("*.o[bf][jf]")) if MESHES.is_dir() else [],
                         ids=lambda p: p.name)
def test_deform_meshes_are_ok(path):
    V, F, rep, repaired = load_checked(path)
    assert rep.ok, rep.summary()
    assert repaired is None
    assert V.dtype == np.float64 and V.flags.c_contiguous and F.dtype == np.int64 and F.flags.c_contiguous


@needs_meshes
@pytest.mark.parametrize("path", sorted(p for p in (MESHES / "bad").rglob("*") if p.is_file()) if MESHES.is_dir()
                         else [], ids=lambda p: p.name)
def test_every_bad_file_loads_or_fails_cleanly(path):
    with time_limit(10):
        try:
            V, F, rep, _ = load_checked(path, repair=True)
        except MeshError as err:
            assert "\n" not in str(err) and path.name in str(err), str(err)
        else:
            assert not rep.blocking, rep.summary()
            assert F.shape[1] == 3 and F.min() >= 0 and F.max() < len(V)


@needs_meshes
def test_load_checked_refuses_then_repairs():
    path = MESHES / "bad/libigl-unit-tests/sliver_tet.ply"
    with pytest.raises(MeshError) as excinfo:
        load_checked(path)
    assert_one_line_error(excinfo, "sliver_tet.ply")
    assert str(excinfo.value) == (f"{path}: 5005 unreferenced vertices; to drop them, repair a copy: "
                                  f"python main.py check {path} --repair --out FIXED.obj")
    V, F, rep, repaired = load_checked(path, repair=True)
    assert V.shape == (4, 3) and rep.ok
    assert repaired.message() == "repaired: dropped 5005 unreferenced vertices"


@needs_meshes
def test_load_checked_keeps_nonmanifold_meshes_with_a_report():
    V, F, rep, repaired = load_checked(MESHES / "bad/common-3d-test-models/teapot.obj")
    assert rep.problems() == ["38 non-manifold vertices"] and not rep.blocking and repaired is None
    assert rep.summary() == ("teapot.obj: 3644 vertices, 6320 faces, 19 edge-connected components, 10 boundary loops; "
                             "problems: 38 non-manifold vertices")


@needs_meshes
def test_suzanne_repair_keeps_polygon_count_in_report():
    V, F, rep, repaired = load_checked(MESHES / "bad/common-3d-test-models/suzanne.obj", repair=True)
    assert repaired.dropped_duplicate == 1 and repaired.message() == "repaired: dropped 1 duplicate face"
    assert rep.non_triangle_faces == 468 and rep.duplicate_faces == 0 and not rep.blocking


@needs_meshes
def test_degenerated_repair_keeps_first_copies():
    V, F = load_mesh(MESHES / "bad/libigl-unit-tests/degenerated.obj")
    V2, F2, repaired = repair_mesh(V, F)
    # each triangle is stored twice in a row, once per orientation: the first stays
    np.testing.assert_array_equal(repaired.face_map, np.arange(0, 24, 2))
    np.testing.assert_array_equal(F2, F[::2])
    assert repaired.dropped_duplicate == 12 and not repaired.dropped_unreferenced


# ---------------------------------------------------------------------------
# Readers on generated files


TRI_OBJ = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def test_single_triangle_is_valid(tmp_path):
    V, F, rep, repaired = load_checked(write(tmp_path, "tri.obj", TRI_OBJ))
    np.testing.assert_array_equal(V, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(F, [[0, 1, 2]])
    assert rep.ok and rep.components == 1 and rep.boundary_loops == 1 and repaired is None
    assert rep.summary() == "tri.obj: 3 vertices, 1 face, 1 edge-connected component, 1 boundary loop; no problems"


@pytest.mark.parametrize("name, data, problem", [
    ("empty.obj", b"", "empty file"),
    ("empty.ply", b"", "empty file"),
    ("garbage.obj", bytes(range(256)) * 8, "binary data"),
    ("garbage.off", bytes(range(256)) * 8, "binary data"),
    ("garbage.ply", bytes(range(256)) * 8, "cannot read PLY file"),
    ("garbage.stl", bytes(range(256)) * 8, "no vertices or faces"),
    ("garbage.glb", bytes(range(256)) * 8, "cannot read GLB file"),
    ("cut_face.obj", TRI_OBJ + "v 0 0 1\nf 1 2", "face 2 has 2 corners (truncated"),
    ("cut_vertex.obj", "v 0 0 0\nv 1 0 0\nv 0 1", "vertex 3 has 2 coordinates (truncated"),
    ("words.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf a b c\n", "malformed face indices"),
    ("points.obj", "v 0 0 0\nv 1 0 0\n", "no faces (a point cloud of 2 vertices)"),
    ("cut.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1", "face 1 declares 3 corners but lists 2"),
    ("short.off", "OFF\n3 2 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", "truncated: header declares 3 vertices and 2"),
    ("binary.off", "OFF BINARY\n", "unsupported OFF variant"),
    ("notes.txt", TRI_OBJ, "unsupported file type '.txt'"),
])
def test_unreadable_files_raise_one_line(tmp_path, name, data, problem):
    path = write(tmp_path, name, data)
    with time_limit(10), pytest.raises(MeshError, match=re.escape(problem)) as excinfo:
        load_mesh(path)
    assert_one_line_error(excinfo, name)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(MeshError, match="missing.obj: no such file"):
        load_mesh(tmp_path / "missing.obj")
    (tmp_path / "folder.obj").mkdir()
    with pytest.raises(MeshError, match="folder.obj: is a directory"):
        load_mesh(tmp_path / "folder.obj")
    (tmp_path / "a.obj").symlink_to(tmp_path / "b.obj")
    (tmp_path / "b.obj").symlink_to(tmp_path / "a.obj")
    with pytest.raises(MeshError) as excinfo:  # was "OSError: [Errno 40] Too many levels of symbolic links: '...'"
        load_mesh(tmp_path / "a.obj")
    assert str(excinfo.value) == f"{tmp_path / 'a.obj'}: too many levels of symbolic links"


@needs_meshes
@pytest.mark.parametrize("source", ["bad/common-3d-test-models/horse.ply", "bad/trimesh/soup.stl"])
def test_truncated_binary_files_raise(tmp_path, source):
    data = (MESHES / source).read_bytes()
    path = write(tmp_path, "cut" + Path(source).suffix, data[: len(data) // 2])
    with pytest.raises(MeshError) as excinfo:
        load_mesh(path)
    assert_one_line_error(excinfo, path.name)


def test_faces_past_the_vertex_list(tmp_path):
    path = write(tmp_path, "past.obj", TRI_OBJ + "f 1 2 9\n")
    with pytest.raises(MeshError, match="1 face with out-of-range vertex indices; to drop them, repair a copy"):
        load_checked(path)
    V, F, rep, repaired = load_checked(path, repair=True)
    assert rep.ok and repaired.dropped_out_of_range == 1
    assert repaired.message() == "repaired: dropped 1 face with out-of-range indices"


def test_nan_coordinates(tmp_path):
    path = write(tmp_path, "nan.obj", "v 0 0 0\nv 1 nan 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n")
    V, F = load_mesh(path)
    rep = validate_mesh(V, F, "nan.obj")
    assert rep.nonfinite_vertices == 1 and rep.fatal == ["1 vertex with non-finite coordinates"]
    with pytest.raises(MeshError, match="non-finite"):
        load_checked(path)
    V2, F2, rep2, repaired = load_checked(path, repair=True)
    assert rep2.ok and np.isfinite(V2).all()
    assert (repaired.dropped_nonfinite_faces, repaired.dropped_unreferenced) == (1, 1)
    np.testing.assert_array_equal(repaired.vertex_map, [0, -1, 1, 2])


def test_obj_syntax(tmp_path):
    text = ("# comment\n"
            "mtllib x.mtl\n"
            "v 0 0 0 1\n"                   # homogeneous w is ignored
            "v\t1 0 0 # trailing comment\n"
            "  v 1 1 0 0.5 0.5 0.5\n"       # leading blanks, vertex colour
            "v 0 1 \\\n 0\n"                # line continuation
            "vt 0 0\nvn 0 0 1\n"
            "usemtl a\nf 1/1/1 2/1/1 3/1/1 4/1/1\n"   # a quad
            "usemtl b\nf -4//1 -3//1 -1//1\n")        # relative indices
    V, F, n_poly = read_mesh(write(tmp_path, "syntax.obj", text))
    np.testing.assert_array_equal(V, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(F, [[0, 1, 2], [0, 2, 3], [0, 1, 3]])  # fan, in file order
    assert n_poly == 1


def test_obj_polygons_are_fanned_in_file_order(tmp_path):
    verts = "".join(f"v {np.cos(a)} {np.sin(a)} 0\n" for a in np.linspace(0, 6, 6))
    V, F, n_poly = read_mesh(write(tmp_path, "poly.obj", verts + "f 1 2 3 4 5 6\nf 1 2 3\nf 1 2 3 4\n"))
    np.testing.assert_array_equal(F, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5], [0, 1, 2], [0, 1, 2], [0, 2, 3]])
    assert n_poly == 2


def test_off_syntax(tmp_path):
    text = ("COFF 4 2 0\n"  # counts on the keyword line
            "# comment\n"
            "0 0 0 255 0 0 255\n1 0 0 255 0 0 255\n\n1 1 0 255 0 0 255\n0 1 0 255 0 0 255\n"
            "4 0 1 2 3 0.5 0.5 0.5\n"  # face colour after the indices
            "3 0 1 3\n")
    V, F, n_poly = read_mesh(write(tmp_path, "syntax.off", text))
    np.testing.assert_array_equal(V, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(F, [[0, 1, 2], [0, 2, 3], [0, 1, 3]])
    assert n_poly == 1


def test_trimesh_formats_keep_order(tmp_path):
    import trimesh

    box = trimesh.creation.box()
    for suffix in (".ply", ".glb"):
        path = tmp_path / f"box{suffix}"
        box.export(path)
        V, F, n_poly = read_mesh(path)
        np.testing.assert_allclose(V, box.vertices)
        np.testing.assert_array_equal(F, box.faces)
        assert n_poly == 0
    box.export(tmp_path / "box.stl")
    V, F = load_mesh(tmp_path / "box.stl")
    assert V.shape == (8, 3) and F.shape == (12, 3)  # STL stores separate triangles: equal corners are one vertex


def test_nothing_left_after_repair(tmp_path):
    path = write(tmp_path, "hopeless.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\nf 1 1 2\n")
    with pytest.raises(MeshError, match=re.escape(
            "hopeless.obj: no vertices, no faces after repair (repaired: dropped 1 face with out-of-range "
            "indices, 1 zero-area face, 3 unreferenced vertices)")) as excinfo:
        load_checked(path, repair=True)
    assert_one_line_error(excinfo, "hopeless.obj")


def test_obj_index_zero_is_out_of_range(tmp_path):
    V, F = load_mesh(write(tmp_path, "zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"))
    assert validate_mesh(V, F).out_of_range_faces == 1


# ---------------------------------------------------------------------------
# validate_mesh on arrays

TET_V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
TET_F = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])


def test_closed_tetrahedron_is_ok():
    rep = validate_mesh(TET_V, TET_F, "tet")
    assert rep.ok and rep.problems() == [] and rep.fatal == [] and rep.blocking == []
    assert (rep.components, rep.boundary_loops, rep.inconsistent_orientation) == (1, 0, 0)
    flipped = TET_F.copy()
    flipped[0] = flipped[0, ::-1]
    assert validate_mesh(TET_V, flipped).inconsistent_orientation == 3


def test_bowtie_vertex_and_nonmanifold_edge():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1]], dtype=float)
    bowtie = validate_mesh(V[:5], [[0, 1, 2], [0, 3, 4]])
    assert (bowtie.nonmanifold_vertices, bowtie.components, bowtie.boundary_loops) == (1, 2, 1)
    fin = validate_mesh(V, [[0, 1, 2], [1, 0, 4], [0, 1, 5]])  # three faces on edge 0-1
    assert (fin.nonmanifold_edges, fin.nonmanifold_vertices, fin.components) == (1, 0, 1)


@pytest.mark.parametrize("V, F, problem", [
    (np.zeros((4, 3)), np.zeros((2, 4), dtype=int), r"faces have shape \(2, 4\)"),
    (np.zeros((4, 2)), np.zeros((2, 3), dtype=int), r"vertices have shape \(4, 2\)"),
    (np.zeros(12), np.zeros((2, 3), dtype=int), r"vertices have shape \(12,\)"),
    (np.zeros((4, 3)), np.zeros((2, 3)), "face indices have dtype float64"),
    (np.array([["a", "b", "c"]]), np.zeros((1, 3), dtype=int), "vertex coordinates have dtype"),
    ([[0, 0, 0], [1, 0]], [[0, 1, 2]], "not a triangle mesh"),
])
def test_garbage_arrays_raise_mesh_error(V, F, problem):
    with pytest.raises(MeshError, match="^label: .*" + problem):
        validate_mesh(V, F, name="label")
    with pytest.raises(MeshError, match=problem):
        repair_mesh(V, F)


def test_empty_mesh_is_fatal():
    rep = validate_mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=int))
    assert rep.fatal == ["no vertices", "no faces"] and not rep.ok


# ---------------------------------------------------------------------------
# repair_mesh

def messy_mesh():
    """Tetrahedron plus one of each problem repair_mesh drops."""
    V = np.vstack([TET_V, [[9, 9, 9], [np.nan, 0, 0], [0.5, 0, 0]]])  # 4 unused, 5 NaN, 6 on edge 0-1
    F = np.vstack([TET_F, [[0, 1, 7], [0, 5, 1], [0, 0, 1], [2, 1, 0], [0, 1, 6]]])
    return V, F


def test_repair_drops_each_problem_once():
    V, F = messy_mesh()
    rep = validate_mesh(V, F)
    assert (rep.out_of_range_faces, rep.nonfinite_vertices, rep.zero_area_faces, rep.duplicate_faces,
            rep.unreferenced_vertices) == (1, 1, 2, 1, 1)
    V2, F2, repaired = repair_mesh(V, F)
    assert (repaired.dropped_out_of_range, repaired.dropped_nonfinite_faces, repaired.dropped_degenerate,
            repaired.dropped_duplicate, repaired.dropped_unreferenced) == (1, 1, 2, 1, 3)
    assert repaired.changed
    assert repaired.message() == ("repaired: dropped 1 face with out-of-range indices, 1 face with non-finite "
                                  "vertices, 2 zero-area faces, 1 duplicate face, 3 unreferenced vertices")
    np.testing.assert_array_equal(repaired.face_map, [0, 1, 2, 3])
    np.testing.assert_array_equal(repaired.vertex_map, [0, 1, 2, 3, -1, -1, -1])
    np.testing.assert_array_equal(V2, TET_V)
    np.testing.assert_array_equal(F2, TET_F)
    assert validate_mesh(V2, F2).ok


def assert_maps_consistent(V, F, V2, F2, repaired: RepairReport):
    kept = np.flatnonzero(repaired.vertex_map >= 0)
    np.testing.assert_array_equal(V2[repaired.vertex_map[kept]], V[kept])
    np.testing.assert_array_equal(repaired.vertex_map[kept], np.arange(len(V2)))  # order kept
    np.testing.assert_array_equal(F2, repaired.vertex_map[F[repaired.face_map]])
    assert np.all(np.diff(repaired.face_map) > 0)
    assert repaired.vertex_map.dtype == np.int64 and repaired.face_map.dtype == np.int64


def assert_idempotent(V2, F2):
    V3, F3, again = repair_mesh(V2, F2)
    assert not again.changed and again.message() == "repair: nothing to drop"
    np.testing.assert_array_equal(V3, V2)
    np.testing.assert_array_equal(F3, F2)
    np.testing.assert_array_equal(again.vertex_map, np.arange(len(V2)))
    np.testing.assert_array_equal(again.face_map, np.arange(len(F2)))


def test_repair_maps_and_idempotence():
    V, F = messy_mesh()
    V2, F2, repaired = repair_mesh(V, F)
    assert_maps_consistent(V, F, V2, F2, repaired)
    assert_idempotent(V2, F2)


@needs_meshes
def test_repair_real_mesh_maps_and_idempotence():
    V, F = load_mesh(MESHES / "bad/common-3d-test-models/stanford-bunny.obj")
    V2, F2, repaired = repair_mesh(V, F)
    assert repaired.dropped_unreferenced == 1113 and len(F2) == len(F)
    assert_maps_consistent(V, F, V2, F2, repaired)
    assert_idempotent(V2, F2)


finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                          st.sampled_from([0.0, 1.0, -1.0, 0.5]))


@st.composite
def small_meshes(draw):
    n = draw(st.integers(0, 7))
    coords = draw(st.lists(finite_or_not, min_size=3 * n, max_size=3 * n))
    m = draw(st.integers(0, 12))
    idx = draw(st.lists(st.integers(-2, n + 1), min_size=3 * m, max_size=3 * m))
    return np.array(coords, dtype=float).reshape(n, 3), np.array(idx, dtype=np.int64).reshape(m, 3)


@settings(max_examples=300, deadline=None)
@given(small_meshes())
def test_repair_property(mesh):
    V, F = mesh
    rep = validate_mesh(V, F)
    V2, F2, repaired = repair_mesh(V, F)
    after = validate_mesh(V2, F2)
    assert (after.zero_area_faces, after.duplicate_faces, after.unreferenced_vertices, after.out_of_range_faces,
            after.nonfinite_vertices) == (0, 0, 0, 0, 0)
    assert after.fatal == [] or after.fatal == ["no vertices", "no faces"]
    assert repaired.dropped_out_of_range == rep.out_of_range_faces
    assert_maps_consistent(V, F, V2, F2, repaired)
    assert_idempotent(V2, F2)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(0, 5), min_size=0, max_size=3), st.lists(st.integers(0, 5), min_size=0, max_size=3),
       st.sampled_from([np.float64, np.int32, np.complex128, object, np.str_]))
def test_any_array_shape_only_raises_mesh_error(v_shape, f_shape, dtype):
    V = np.zeros(v_shape, dtype=dtype)
    F = np.zeros(f_shape, dtype=np.int64)
    for call in (lambda: validate_mesh(V, F), lambda: repair_mesh(V, F), lambda: validate_mesh(F, V)):
        with contextlib.suppress(MeshError):
            call()


obj_alphabet = st.sampled_from(list("vf0123456789 -./#\n\tnaie\\") + ["v ", "f ", "\nv 1 2 3", "\nf 1 2 3"])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(obj_alphabet, max_size=60).map("".join), st.sampled_from([".obj", ".off"]),
       st.booleans())
def test_text_reader_fuzz_only_raises_mesh_error(text, suffix, with_header):
    if suffix == ".off" and with_header:
        text = "OFF\n" + text
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / ("fuzz" + suffix)
        path.write_text(text, encoding="latin-1")
        try:
            V, F, n_poly = read_mesh(path)
        except MeshError as err:
            assert "\n" not in str(err) and "fuzz" in str(err)
        else:
            assert V.shape[1] == 3 and F.shape[1] == 3 and len(F) > 0 and n_poly >= 0


# ---------------------------------------------------------------------------
# mesh_hash


def test_mesh_hash():
    h = mesh_hash(TET_V, TET_F)
    assert len(h) == 64 and h == mesh_hash(TET_V.tolist(), TET_F.astype(np.int32))
    assert h != mesh_hash(TET_V + 1e-12, TET_F)
    assert h != mesh_hash(TET_V, TET_F[:, [1, 0, 2]])
    assert h != mesh_hash(TET_V, TET_F[:3])
    # same bytes, different split between V and F
    assert mesh_hash(np.zeros((2, 3)), np.zeros((0, 3))) != mesh_hash(np.zeros((1, 3)), np.zeros((1, 3)))


# ---------------------------------------------------------------------------
# STL: corners at equal coordinates are one vertex


def _stl(path: Path, V: np.ndarray, F: np.ndarray) -> Path:
    import trimesh

    trimesh.Trimesh(V, F, process=False).export(path)  # binary STL: three float32 corners per triangle
    return path


def test_stl_corners_at_equal_coordinates_are_merged_exactly(tmp_path):
    """An STL export of the closed critter loaded as 3,020 separate triangles (3,020 components); its corners at
    exactly equal coordinates are one vertex now, in order of first appearance, as libigl's zero-tolerance merge."""
    import igl
    import trimesh

    from njf.shapes import critter

    path = _stl(tmp_path / "crit.stl", *critter("coarse"))
    V, F, rep, repaired = load_checked(path)
    assert rep.summary() == ("crit.stl: 1512 vertices (merged from 9060 STL corners), 3020 faces, "
                             "1 edge-connected component, 0 boundary loops; no problems") and repaired is None
    corners = np.asarray(trimesh.load(path, process=False).vertices)  # the file's corners, one per face corner
    np.testing.assert_array_equal(V[F].reshape(-1, 3), corners)  # every corner keeps its exact coordinates
    first = np.unique(F.ravel(), return_index=True)[1]
    assert (np.diff(first) > 0).all()  # numbered in order of first appearance
    SV, _, _, SF = igl.remove_duplicate_vertices(*igl.read_triangle_mesh(str(path)), 0.0)
    assert len(SV) == len(V) and np.array_equal(SV[SF], V[F])


def test_stl_corners_one_bit_apart_stay_apart(tmp_path):
    """No tolerance: a corner nudged by one float32 step is a separate vertex (an open seam the report shows);
    0.0 and -0.0 are equal coordinates."""
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    F = np.array([[0, 1, 2], [2, 1, 3]])
    path = _stl(tmp_path / "pair.stl", V, F)
    data = bytearray(path.read_bytes())
    first_corner_of_second = 84 + 50 + 12  # header, count, first triangle; then the normal
    data[first_corner_of_second:first_corner_of_second + 4] = np.float32(-0.0).tobytes()  # (-0, 1, 0) is (0, 1, 0)
    nudged = 84 + 50 + 12 + 12  # second corner of the second triangle, (1, 0, 0)
    data[nudged:nudged + 4] = np.nextafter(np.float32(1), np.float32(2)).tobytes()
    path.write_bytes(bytes(data))
    V2, F2, rep, _ = load_checked(path)
    assert (len(V2), rep.components, rep.boundary_loops) == (5, 2, 1)
    np.testing.assert_array_equal(F2, [[0, 1, 2], [2, 3, 4]])


# ---------------------------------------------------------------------------
# The remedy a refusal names


@needs_meshes
def test_refusal_names_the_repair_the_caller_offers_and_what_repair_keeps():
    """The refusal said "rerun with repair to drop them" in commands without a repair option, and listed
    non-manifold vertices among what repair drops (it never does)."""
    path = MESHES / "bad/cgal/fused_vertices.off"
    with pytest.raises(MeshError) as excinfo:
        load_checked(path)
    assert str(excinfo.value) == (f"{path}: 7 zero-area faces; to drop them, repair a copy: python main.py check "
                                  f"{path} --repair --out FIXED.obj (repair keeps what does not block a solve: "
                                  "5 non-manifold vertices)")
    with pytest.raises(MeshError) as excinfo:
        load_checked(path, repair_option="--repair")
    assert str(excinfo.value) == (f"{path}: 7 zero-area faces; rerun with --repair to drop them (repair keeps what "
                                  "does not block a solve: 5 non-manifold vertices)")


def test_refusal_quotes_the_file_for_the_shell(tmp_path):
    path = write(tmp_path, "my mesh.obj", TRI_OBJ + "v 5 5 5\n")
    with pytest.raises(MeshError) as excinfo:
        load_checked(path)
    assert str(excinfo.value).endswith(f"python main.py check '{path}' --repair --out FIXED.obj")


# ---------------------------------------------------------------------------
# python main.py check and prepare


def run_cli(argv, capsys) -> tuple[int, list[str], list[str]]:
    from njf.cli import main

    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out.splitlines(), err.splitlines()


@needs_meshes
def test_check_and_prepare_say_which_components_they_count(tmp_path, capsys):
    """After repairing fused_vertices.off, check said "6 components" and prepare "1 component(s)": faces joined
    through edges, vertices joined through faces (what the Poisson solve pins)."""
    path = MESHES / "bad/cgal/fused_vertices.off"
    rc, out, _ = run_cli(["check", path, "--repair"], capsys)
    # the repaired mesh's report, said after the repair (first, it read as the file's: "...; no problems")
    assert rc == 0 and out == [f"{path}: repaired: dropped 7 zero-area faces",
                               "fused_vertices.off after the repair: 40 vertices, 38 faces, 6 edge-connected "
                               "components, 1 boundary loop; problems: 9 non-manifold vertices"]
    rc, out, _ = run_cli(["prepare", path, "--repair"], capsys)
    assert rc == 0 and out[-1].startswith(f"{path}: 40 vertices, 38 faces, 1 vertex-connected component; computed")


@needs_meshes
def test_check_and_prepare_point_at_their_own_repair_flag(capsys):
    path = MESHES / "bad/libigl-unit-tests/sliver_tet.ply"
    for command in ("check", "prepare"):
        rc, out, err = run_cli([command, path], capsys)
        assert (rc, out) == (2, [])
        assert err == [f"error: {path}: 5005 unreferenced vertices; rerun with --repair to drop them"]


def test_check_of_an_stl_says_its_corners_were_merged(tmp_path, capsys):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    path = _stl(tmp_path / "tet.stl", V, TET_F)
    rc, out, err = run_cli(["check", path], capsys)
    assert (rc, err) == (0, []) and out == ["tet.stl: 4 vertices (merged from 12 STL corners), 4 faces, "
                                            "1 edge-connected component, 0 boundary loops; no problems"]


def test_check_output_lines_escape_control_characters(tmp_path, capsys):
    """A file named ok<newline>name.obj split check's summary and "wrote" line over several lines."""
    path = write(tmp_path, "ok\nname.obj", TRI_OBJ)
    out_path = tmp_path / "o\nut.obj"
    rc, out, err = run_cli(["check", path, "--out", out_path], capsys)
    assert (rc, err) == (0, []) and out == [
        "ok\\nname.obj: 3 vertices, 1 face, 1 edge-connected component, 1 boundary loop; no problems",
        f"wrote {tmp_path}/o\\nut.obj"]
    assert load_mesh(out_path)[1].tolist() == [[0, 1, 2]]


def test_say_shortens_long_numbers_and_escapes(capsys):
    from njf.cli import say

    say("note: head moved " + "1" * 33 + "% of the farthest move\x1b[31m")
    assert capsys.readouterr().out == "note: head moved 11111111... (33 digits)% of the farthest move\\x1b[31m\n"


# ---------------------------------------------------------------------------
# check --out carries texture coordinates


@needs_meshes
def test_check_out_keeps_texture_coordinates_bit_for_bit(tmp_path, capsys):
    """spot.obj's 3,225 vt lines came out as none."""
    from njf.uvmap import read_uv

    spot = MESHES / "deform/common-3d-test-models/spot.obj"
    rc, out, err = run_cli(["check", spot, "--out", tmp_path / "spot.obj"], capsys)
    assert (rc, err, out[-1]) == (0, [], f"wrote {tmp_path / 'spot.obj'} (with the texture coordinates)")
    before, after = read_uv(spot), read_uv(tmp_path / "spot.obj")
    assert before.corners.shape == (5856, 3, 2) and np.array_equal(after.corners, before.corners)
    written = (tmp_path / "spot.obj").read_text().splitlines()
    assert sum(line.startswith("vt ") for line in written) == 3225  # one per distinct value, as read (was 17,568)
    rc, out, err = run_cli(["check", spot, "--out", tmp_path / "spot.ply"], capsys)
    assert (rc, out[-1]) == (0, f"wrote {tmp_path / 'spot.ply'}")
    assert err == [f"note: {tmp_path / 'spot.ply'}: PLY holds no texture coordinates, so those of {spot} are not "
                   "written (write .obj to keep them)"]


def test_check_repair_out_keeps_the_texture_coordinates_of_the_kept_faces(tmp_path, capsys):
    from njf.uvmap import read_uv

    text = ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 7 7 7\n"
            "vt 0.1 0.2\nvt 0.30000000000000004 0.4\nvt 0.5 0.6\nvt 0.7 0.8\nvt 0.9 1e-300\n"
            "f 1/1 2/2 3/3\nf 1/1 2/2 3/3\nf 3/5 2/2 4/4\n")  # a duplicate face, an unused vertex, a seam at vertex 3
    path = write(tmp_path, "seam.obj", text)
    rc, out, err = run_cli(["check", path, "--repair", "--out", tmp_path / "fixed.obj"], capsys)
    assert (rc, err) == (0, []) and out[0] == f"{path}: repaired: dropped 1 duplicate face, 1 unreferenced vertex"
    assert out[1].startswith("seam.obj after the repair: 4 vertices, 2 faces") and out[2:] == [
        f"wrote {tmp_path / 'fixed.obj'} (with the texture coordinates)"]
    np.testing.assert_array_equal(read_uv(tmp_path / "fixed.obj").corners, read_uv(path).corners[[0, 2]])


def test_check_out_notes_texture_coordinates_it_cannot_carry(tmp_path, capsys):
    path = write(tmp_path, "half.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2 3\n")
    rc, out, err = run_cli(["check", path, "--out", tmp_path / "o.obj"], capsys)
    assert (rc, out[-1]) == (0, f"wrote {tmp_path / 'o.obj'}")
    assert err == [f"note: {path}: face 1 has a corner without a texture coordinate; {tmp_path / 'o.obj'} is "
                   "written without texture coordinates"]
