"""Mesh validation at its documented boundaries: the zero-area threshold, what it measures, the solve's refusal."""
import numpy as np
import pytest

from njf.errors import MeshError
from njf.mesh import check_solvable, load_checked, repair_mesh, solve_blockers, validate_mesh
from njf.operators import MeshOperators

#: The README's zero-area rule: area <= 1e-14 * diag**2 (not read from njf.mesh, so a changed constant shows).
REL = 1e-14


def sliver_mesh(twice_area: float, far_vertex: bool = False):
    """A unit right triangle (bounding-box diagonal**2 = 2) and a sliver on its edge 0-1 whose doubled area is
    exactly ``twice_area`` (base 1, apex ``twice_area`` above the plane: the diagonal**2 rounds to 2 still);
    optionally an unreferenced vertex far away."""
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.5, 0, twice_area]])
    if far_vertex:
        V = np.vstack([V, [[100.0, 100, 100]]])
    return V, np.array([[0, 1, 2], [1, 0, 3]])


def test_the_zero_area_threshold_is_inclusive_and_exactly_one_e_minus_14_of_the_squared_diagonal():
    limit = 2 * (2 * REL)  # twice the largest zero area for diag**2 = 2 (4e-14, exact in binary up to the power 2)
    at = validate_mesh(*sliver_mesh(limit))
    assert at.zero_area_faces == 1 and at.blocking == ["1 zero-area face"]
    for above in (np.nextafter(limit, 1.0), 2 * limit, 9 * limit):
        assert validate_mesh(*sliver_mesh(above)).zero_area_faces == 0, above
        assert solve_blockers(*sliver_mesh(above)) == []
    assert repair_mesh(*sliver_mesh(limit))[2].dropped_degenerate == 1
    assert repair_mesh(*sliver_mesh(2 * limit))[2].dropped_degenerate == 0


def test_the_zero_area_diagonal_is_that_of_the_used_vertices():
    """An unreferenced vertex 100 away does not make a sliver zero-area: the diagonal is the used vertices'."""
    V, F = sliver_mesh(2 * 4 * REL, far_vertex=True)
    rep = validate_mesh(V, F)
    assert (rep.zero_area_faces, rep.unreferenced_vertices) == (0, 1)
    V2, F2, repaired = repair_mesh(V, F)
    assert (repaired.dropped_degenerate, repaired.dropped_unreferenced, len(F2)) == (0, 1, 2)
    assert validate_mesh(V2, F2).ok


def test_a_collinear_face_without_a_repeated_index_is_refused_by_the_solve():
    """check_solvable measures areas, not only repeated indices: three distinct collinear vertices are refused."""
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.5, 0, 0]])
    F = np.array([[0, 1, 2], [0, 3, 1]])  # face 1 lies on the edge 0-1: area exactly 0
    assert solve_blockers(V, F) == ["1 zero-area face"]
    with pytest.raises(MeshError, match=r"^mesh: 1 zero-area face; cannot build a Poisson system"):
        check_solvable(V, F)
    with pytest.raises(MeshError, match="1 zero-area face"):
        MeshOperators.build(V, F)


def test_an_stl_whose_corners_are_all_distinct_says_nothing_was_merged(tmp_path):
    import trimesh

    path = tmp_path / "one.stl"
    trimesh.Trimesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]), process=False).export(path)
    V, F, rep, _ = load_checked(path)
    assert (len(V), rep.stl_corners) == (3, 3)
    assert rep.summary() == "one.stl: 3 vertices, 1 face, 1 edge-connected component, 1 boundary loop; no problems"


def test_an_stl_with_an_upper_case_extension_reports_its_merged_corners(tmp_path):
    import trimesh

    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    F = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    path = tmp_path / "TET.STL"
    trimesh.Trimesh(V, F, process=False).export(path, file_type="stl")
    V2, F2, rep, _ = load_checked(path)
    assert (len(V2), rep.stl_corners) == (4, 12)
    assert rep.summary().startswith("TET.STL: 4 vertices (merged from 12 STL corners), 4 faces")
