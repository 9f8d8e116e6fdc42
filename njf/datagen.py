"""Ground truth for training NJF: ``python main.py generate {arap,pose,uv}``.

Every generator writes a data set folder in the format of :mod:`njf.dataset`.

``arap``
    Named handle regions (for the critter by default the four feet, the head
    and the tail, :func:`njf.shapes.critter_handle_regions`) are each
    translated rigidly by a random vector drawn uniformly from the ball of
    radius ``max_displacement`` times the mesh's bounding-box diagonal
    (default 0.25); ARAP solves for the rest. ``z`` is the handles' target
    centroids (rest centroid plus displacement) concatenated in handle order.
``pose``
    The critter's joint angles (:data:`POSE_PARAMETERS`), each drawn
    uniformly from its range. Forward kinematics over
    :data:`njf.shapes.CRITTER_SKELETON` (:func:`bone_transforms`) gives every
    bone a rigid transform, each bone's core (:func:`bone_cores`) moves
    rigidly with its bone, and ARAP solves for the rest, starting from every
    vertex moved with its nearest bone. ``z`` is the angles in radians.
``uv``
    UV parameterizations of disk patches (§4.1, :mod:`njf.uvdata`). Sample
    ``k`` picks a source mesh uniformly, a seed triangle with probability
    proportional to its area and a radius uniformly between ``min_radius``
    and ``max_radius`` times the source's bounding-box diagonal, grows a disk
    patch, aligns it to the plane, parameterizes it with SLIM to
    convergence, aligns the map to the patch and samples the PointNet input
    (``points``, drawn from the same generator). The sources are the
    ``--mesh`` files, or else the procedural critter at ``target_faces`` and
    ``4 * target_faces`` triangles and the three :func:`njf.shapes.patch`
    kinds at ``target_faces``. Seeds giving no disk of ``min_faces``
    triangles, and SLIM solves that do not converge or invert triangles, are
    dropped with their reason.

ARAP and its convergence
------------------------
libigl's local-global ARAP with the *spokes* energy and cotangent weights
``w_ij`` (``igl.cotmatrix``)::

    E(U) = sum_i sum_{j in N(i)} w_ij |(u_i - u_j) - R_i (v_i - v_j)|^2

where ``R_i`` is the best-fit rotation of vertex ``i``'s spokes for ``U``
(``igl.fit_rotations``, libigl's own local step). :class:`ArapSolver` runs one
libigl iteration per call and evaluates ``E_k`` after iteration ``k`` (``E_0``:
the initial guess with the constraints imposed). It stops at the first ``k``
with ``|E_{k-1} - E_k| / max(E_{k-1}, floor) < tolerance`` (default 1e-6),
``floor = 1e-6 * sum_ij |w_ij| |v_i - v_j|^2`` (the energy of collapsing the
mesh to a point). The floor keeps near-rigid targets (zero energy) from
chasing noise: libigl's local step fits rotations in single precision, so
its iterates jitter by about 1e-14 of that scale in energy and 3e-6 of the
bounding-box diagonal in position (zero displacement reproduces the rest
shape to that accuracy). Constrained vertices equal their targets exactly. A sample still above the tolerance after
``max_iterations``, with non-finite positions, or with inverted triangles
(:func:`njf.metrics.inverted_3d`) is dropped and its reason recorded.

``--energy`` picks libigl's other energies (:data:`ARAP_ENERGIES`): ``spokes-and-rims``, and ``volumetric``,
the paper's §4.3 ground truth, where ``E`` sums over the tetrahedra of the surface's interior
(:mod:`njf.tetmesh`) with one rotation each, the sample being the surface's vertices of the solution; the
stopping test is the same.

Shards and resume
-----------------
``--shard i/n`` is 1-based: shard ``i`` computes the samples ``k`` with
``k % n == i - 1``. Sample ``k`` draws only from ``np.random.default_rng([seed, k])``
and the solve is deterministic, so any split into shards and any resume give
the same files (byte for byte: see :func:`njf.dataset.write_sample`). A rerun
skips samples with a valid ``.npz`` or ``.dropped.json`` file, recomputes
corrupt ones and removes its shard's stale temporary files. Every shard
writes ``dataset.json`` (and, for ``arap`` and ``pose``, ``source.obj``) with
the same content and refuses a folder holding a different data set. All
generators share this loop (:func:`_run`); each supplies a job
(:class:`_ArapJob`, :class:`_UvJob`) that draws and solves one sample.
``--jobs N`` computes one shard's samples in N worker processes
(:mod:`njf.parallel`), each with a job of its own, the shard's locks held by
the run; the files are again the same.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Protocol, Sequence

import igl
import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from . import dataset as ds
from . import uvdata
from .atomic import file_in_the_way
from .cli import say
from .errors import MeshError, OptionsError
from .features import MAX_POINTS, FeatureOptions
from .files import parse_json, read_json
from .locks import held, shared
from .mesh import load_checked, mesh_hash
from .metrics import inverted_3d
from .operators import bbox_diagonal, vertex_components
from .options import MAX_NAME, is_name, options_from_dict
from .runtime import usable_cores

# --------------------------------------------------------------------------
# Pose parameters: plain data
# --------------------------------------------------------------------------

_X, _Y, _Z, _NEG_Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, -1.0)
_LEGS = ("fl", "fr", "bl", "br")

#: The critter's pose parameters in ``z`` order (the viewer's sliders).
#: ``bone`` turns about its head joint by ``angle`` around ``axis``, given in
#: world coordinates of the rest pose (+x forward, +y up, +z the critter's
#: right); several parameters of one bone compose in this order (the first
#: outermost). Ranges are in degrees; every default is 0, the rest pose.
#: Positive angles: yaw turns counter-clockwise seen from above, pitch lifts
#: the nose, roll lowers the right side, ``tail_pitch`` and ``tail_tip_pitch``
#: lift the tail, ``hip_swing_*`` swings the foot forward and ``knee_bend_*``
#: folds the leg (front feet go back, hind feet forward).
POSE_PARAMETERS: tuple[dict, ...] = (
    {"name": "root_yaw", "bone": "spine", "axis": _Y, "min_deg": -30.0, "max_deg": 30.0},
    {"name": "root_pitch", "bone": "spine", "axis": _Z, "min_deg": -15.0, "max_deg": 15.0},
    {"name": "root_roll", "bone": "spine", "axis": _X, "min_deg": -15.0, "max_deg": 15.0},
    {"name": "neck_pitch", "bone": "neck", "axis": _Z, "min_deg": -30.0, "max_deg": 30.0},
    {"name": "neck_yaw", "bone": "neck", "axis": _Y, "min_deg": -30.0, "max_deg": 30.0},
    {"name": "head_pitch", "bone": "head", "axis": _Z, "min_deg": -30.0, "max_deg": 30.0},
    {"name": "head_yaw", "bone": "head", "axis": _Y, "min_deg": -40.0, "max_deg": 40.0},
    {"name": "tail_pitch", "bone": "tail_base", "axis": _NEG_Z, "min_deg": -30.0, "max_deg": 30.0},
    {"name": "tail_yaw", "bone": "tail_base", "axis": _Y, "min_deg": -40.0, "max_deg": 40.0},
    {"name": "tail_tip_pitch", "bone": "tail_tip", "axis": _NEG_Z, "min_deg": -30.0, "max_deg": 30.0},
    *({"name": f"hip_swing_{leg}", "bone": f"upper_leg_{leg}", "axis": _Z, "min_deg": -30.0, "max_deg": 30.0}
      for leg in _LEGS),
    *({"name": f"knee_bend_{leg}", "bone": f"lower_leg_{leg}", "axis": _NEG_Z if leg[0] == "f" else _Z,
       "min_deg": 0.0, "max_deg": 60.0} for leg in _LEGS),
)

#: Most worker processes of one ``generate`` run (``--jobs``).
MAX_JOBS = 256
#: Relative floor of the convergence test's denominator (see the module docstring).
ENERGY_FLOOR = 1e-6
_SOURCE_RTOL = 1e-7  # an existing source.obj may differ from the requested mesh by its 8 written decimals
_SOURCE_ATOL = 1e-8


# --------------------------------------------------------------------------
# Options
# --------------------------------------------------------------------------

def _require(ok: bool, what: str, message: str) -> None:
    """Raise :class:`OptionsError` ``"what: message"`` unless ``ok``."""
    if not ok:
        raise OptionsError(f"{what}: {message}")


@dataclass(frozen=True)
class SolverOptions:
    """Convergence settings of every generator (ARAP; SLIM for ``uv``).

    Attributes
    ----------
    max_iterations : int
        Iteration cap; a sample not converged by then is dropped.
    tolerance : float
        Stop when the relative energy change of one iteration is below this.
    """

    max_iterations: int = 5000
    tolerance: float = 1e-6

    def __post_init__(self):
        what = type(self).__name__
        _require(isinstance(self.max_iterations, int) and self.max_iterations >= 1, what,
                 f"max_iterations must be a positive integer, got {self.max_iterations!r}")
        _require(0.0 < self.tolerance < 1.0, what, f"tolerance must be in (0, 1), got {self.tolerance!r}")


#: Largest ``max_displacement``: on the coarse critter, 0.5 diagonals dropped 16 of 20 samples for inverted
#: triangles and 1 dropped all 20 (1e300 overflowed the energy), so a larger radius only wastes the run.
MAX_DISPLACEMENT = 1.0


#: libigl's ARAP energies (``--energy``): ``spokes`` fits each vertex's rotation to its own edges (the default, which
#: every shipped data set used), ``spokes-and-rims`` to the edges of its triangles too (libigl's own default for
#: surfaces), which keeps the rest shape on meshes with obtuse triangles where the spokes do not
#: (:func:`check_rest_kept`). ``volumetric`` is the paper's §4.3 ground truth: the surface filled with tetrahedra
#: (:func:`njf.tetmesh.tetrahedralize`), one rotation per tetrahedron fitted to its six cotangent-weighted edges
#: (libigl's elements energy, its default for tetrahedra), the surface's vertices read off the solution. Per-vertex
#: spokes on tetrahedra do not keep the rest shape (18% of a tetrahedral mesh's cotangent weights are negative: the
#: coarse critter's bent by 0.13 of the diagonal at rest), the elements energy does (1e-8).
ARAP_ENERGIES = {"spokes": igl.ARAP_ENERGY_TYPE_SPOKES, "spokes-and-rims": igl.ARAP_ENERGY_TYPE_SPOKES_AND_RIMS,
                 "volumetric": igl.ARAP_ENERGY_TYPE_ELEMENTS}
#: The six edges of a tetrahedron in the order of ``igl.cotmatrix_entries``' columns.
_TET_EDGES = np.array([[1, 2], [2, 0], [0, 1], [3, 0], [3, 1], [3, 2]])


@dataclass(frozen=True)
class ArapEnergyOptions(SolverOptions):
    """Options of the ARAP generators (``arap``, ``pose``).

    Attributes
    ----------
    energy : {"auto", "spokes", "spokes-and-rims"}
        See :data:`ARAP_ENERGIES`; ``"auto"`` (the default) is the spokes where they keep the mesh's
        rest shape, else the rims (:func:`check_rest_kept` chooses, and the generator says so). What was
        used is recorded in ``params``, and only when it is not ``"spokes"``, so that the data sets made
        before the option existed keep their identity.
    """

    energy: str = "auto"

    def __post_init__(self):
        super().__post_init__()
        _require(self.energy in ("auto", *ARAP_ENERGIES), type(self).__name__,
                 f"energy must be one of auto, {', '.join(ARAP_ENERGIES)}, got {self.energy!r}")

    def recorded(self) -> dict:
        """The ``params`` entries of ``dataset.json``."""
        return {k: v for k, v in dataclasses.asdict(self).items() if (k, v) != ("energy", "spokes")}


@dataclass(frozen=True)
class ArapOptions(ArapEnergyOptions):
    """Options of the ``arap`` generator.

    Attributes
    ----------
    max_displacement : float
        Each handle moves by a vector drawn uniformly from the ball of this
        radius times the bounding-box diagonal, 0 to :data:`MAX_DISPLACEMENT`.
    """

    max_displacement: float = 0.25

    def __post_init__(self):
        super().__post_init__()
        _require(0.0 <= self.max_displacement <= MAX_DISPLACEMENT, "ArapOptions",
                 f"max_displacement must be from 0 to {MAX_DISPLACEMENT:g} bounding-box diagonals, "
                 f"got {self.max_displacement!r}")


@dataclass(frozen=True)
class PoseOptions(ArapEnergyOptions):
    """Options of the ``pose`` generator (see :func:`bone_cores`).

    Attributes
    ----------
    core_radius : float
        Largest distance of a core vertex from its bone segment (mesh units).
    core_gap : float
        A core vertex is at least this much closer to its bone than to any other.
    """

    core_radius: float = 0.1
    core_gap: float = 0.02

    def __post_init__(self):
        super().__post_init__()
        _require(0.0 < self.core_radius < np.inf, "PoseOptions",
                 f"core_radius must be finite and > 0, got {self.core_radius!r}")
        _require(0.0 <= self.core_gap < np.inf, "PoseOptions",
                 f"core_gap must be finite and >= 0, got {self.core_gap!r}")


@dataclass(frozen=True)
class UvOptions(SolverOptions):
    """Options of the ``uv`` generator (see the module docstring and :mod:`njf.uvdata`).

    Attributes
    ----------
    max_iterations, tolerance
        SLIM's iteration cap and convergence tolerance.
    min_radius, max_radius : float
        Patch radii are uniform in this range, as fractions of the source's
        bounding-box diagonal.
    target_faces : int
        Triangles of the procedural sources (ignored with ``--mesh``), 1,000 to 250,000.
    min_faces : int
        Smaller patches are dropped.
    points : int
        PointNet input points per sample (1024 in the paper).
    max_projection_folds : float
        Largest fraction of a patch's triangles that its projection onto its plane
        may invert; patches beyond it are dropped before SLIM runs. 0 keeps only
        patches that are height fields over their plane; 1 (default) keeps all.
    """

    max_iterations: int = 1000
    tolerance: float = 1e-6
    min_radius: float = 0.1
    max_radius: float = 0.3
    target_faces: int = 2000
    min_faces: int = 50
    points: int = 1024
    max_projection_folds: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        _require(0.0 < self.min_radius <= self.max_radius < np.inf, "UvOptions",
                 f"need 0 < min_radius <= max_radius, got {self.min_radius!r} and {self.max_radius!r}")
        for name, low, high in (("target_faces", 1000, 250_000), ("min_faces", 1, np.inf),
                                ("points", 1, MAX_POINTS)):
            value = getattr(self, name)
            _require(isinstance(value, int) and low <= value <= high, "UvOptions",
                     f"{name} must be an integer in [{low}, {high}], got {value!r}")
        _require(0.0 <= self.max_projection_folds <= 1.0, "UvOptions",
                 f"max_projection_folds must be in [0, 1], got {self.max_projection_folds!r}")


_OPTIONS = {"arap": ArapOptions, "pose": PoseOptions, "uv": UvOptions}


def recorded_options(kind: str, params: dict, what: str = "params"):
    """The options a data set of ``kind`` records in its ``params`` (the source's ``mesh`` label aside), which
    messages call ``what``.

    Raises
    ------
    OptionsError
        ``params`` holds an option the generator does not take or a value it refuses (a hand edit, or a set made
        before a bound existed): ``max_displacement: 1.5`` read every sample and trained an epoch before the
        model file's writer refused it.
    """
    return options_from_dict(_OPTIONS[kind], {k: v for k, v in params.items() if k != "mesh"}, what)


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` (1-based, ``1 <= i <= n``) -> ``(i - 1, n)``; :class:`OptionsError` otherwise."""
    match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not match or not 1 <= int(match[1]) <= int(match[2]):
        raise OptionsError(f"--shard: expected i/n with 1 <= i <= n (e.g. 3/8), got {text!r}")
    return int(match[1]) - 1, int(match[2])


# --------------------------------------------------------------------------
# ARAP to convergence
# --------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Solution:
    """Result of :meth:`ArapSolver.solve`.

    Attributes
    ----------
    X : (n, 3) float64
        Deformed vertices.
    iterations : int
    rel_change : float
        Relative energy change of the last iteration (NaN if the energy became non-finite).
    energy : float
        ARAP energy of ``X``.
    converged : bool
    state : (N, 3) float64
        Every node the solve moved, to continue from (``U0`` of :meth:`ArapSolver.solve`): ``X`` itself for a
        surface energy, ``X`` and then the interior nodes for the volumetric one.
    """

    X: np.ndarray
    iterations: int
    rel_change: float
    energy: float
    converged: bool
    state: np.ndarray


def _check_constrained(F: np.ndarray, n: int, b: np.ndarray) -> None:
    """Raise :class:`MeshError` if some connected component has no constrained vertex (singular ARAP)."""
    count, labels = vertex_components(F, n)
    free = count - len(np.unique(labels[b]))
    if free:
        raise MeshError(f"ARAP: {free} of {count} mesh components have no constrained vertex; "
                        "give every component a handle")


#: Largest bend of the rest shape, as a fraction of the bounding-box diagonal, that libigl's ARAP may make with
#: every handle at rest (:func:`check_rest_kept`): a pixel of a 1000-pixel view. Its single-precision rotation
#: fits leave about 3e-6 (2.0e-6 on the coarse critter, 3.2e-6 on the medium one, 1.0e-5 on the armadillo);
#: libigl's own decimated knight bends by 0.17 there, with 22 triangles turned inside out, fertility by 0.07 and
#: the shared elephant by 0.036 with none, which the generator kept as "converged" samples.
REST_DRIFT_MAX = 1e-3
#: Iterations of the rest-shape check, whether or not the energy settles before: on spot, the rest shape is
#: an unstable fixed point (2e-6 after 7 iterations, where the energy had settled, then 1e-2 after 50 and 1.8e-2
#: after 200), so the parts of a sample far from the moved handles drifted while the rest converged; a sample
#: takes a median of 132 iterations on the coarse critter, which stays at 2.3e-6 through 500.
REST_ITERATIONS = 200


def check_rest_kept(V: np.ndarray, F: np.ndarray, problem, options, name: str) -> tuple[ArapSolver, str | None]:
    """The ARAP solver to generate with, refusing a mesh on which its energy deforms the rest shape with every
    handle (or bone) at rest.

    The spokes energy's local step fits each vertex's rotation to its cotangent-weighted edges; with
    negative weights (obtuse triangles) that fit can turn away from the identity at rest, so the solve
    drifts off a shape nobody moved, and every sample's ground truth carries that drift. The rims (each
    vertex's rotation fitted to the edges of its triangles too) keep it on every mesh measured: ``"auto"``
    takes them where the spokes fail, and a refusal of the spokes says whether the rims would do.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    problem : HandleProblem or PoseProblem
        Its ``b``, ``rest_z`` and ``constraints``.
    options : ArapOptions or PoseOptions
        Its ``energy`` (``"auto"``, or one of :data:`ARAP_ENERGIES`) and convergence settings.
    name : str
        The mesh, for the messages.

    Returns
    -------
    solver : ArapSolver
        Of the energy to use (its ``energy``), precomputed for ``V, F, problem.b``.
    note : str or None
        What ``"auto"`` chose and why, when it chose the rims.

    Raises
    ------
    MeshError
        A mesh component without a constrained vertex, or a drift above :data:`REST_DRIFT_MAX`.
    """
    first = "spokes" if options.energy == "auto" else options.energy
    try:
        solver = ArapSolver(V, F, problem.b, options, first)
    except MeshError as err:
        raise MeshError(f"{name}: {err}") from None
    drift = rest_drift(solver, V, F, problem)
    if drift <= REST_DRIFT_MAX:
        return solver, None
    if not np.isfinite(drift):
        raise MeshError(f"{name}: libigl's ARAP gives no finite solution on this mesh even with every handle at rest")
    negative = solver.negative_edges()
    obtuse = "tetrahedra" if solver.elements.shape[1] == 4 else "triangles"
    why = (f"{negative} edges have negative cotangent weights, from obtuse {obtuse}" if negative else
           "no cotangent weight is negative")
    bend = (f"libigl's ARAP ({first}) does not keep this mesh's rest shape: with every handle at rest it bends it by "
            f"up to {drift:.2g} of the bounding-box diagonal ({why})")
    fix = "remesh it into well-shaped triangles (isotropic remeshing) first"
    if first == "spokes":
        rims_solver = ArapSolver(V, F, problem.b, options, "spokes-and-rims")
        rims = rest_drift(rims_solver, V, F, problem)
        if rims <= REST_DRIFT_MAX:
            if options.energy == "auto":
                return rims_solver, (f"{name}: {bend}; generating with --energy spokes-and-rims, which keeps it "
                                     f"(it bends by {rims:.2g})")
            fix = f"--energy spokes-and-rims keeps it (it bends by {rims:.2g}), or {fix}"
    raise MeshError(f"{name}: {bend}, so every sample would carry that deformation; {fix}")


def rest_drift(solver: ArapSolver, V: np.ndarray, F: np.ndarray, problem) -> float:
    """How far :data:`REST_ITERATIONS` iterations of ``solver`` from the rest shape ``V``, every handle of ``problem``
    at rest, bend it (:func:`nonrigid_drift`, as a fraction of the bounding-box diagonal; inf if not finite)."""
    X = solver.iterate(*problem.constraints(problem.rest_z), REST_ITERATIONS)
    return nonrigid_drift(V, X, F) / bbox_diagonal(V)


def nonrigid_drift(V: np.ndarray, X: np.ndarray, F: np.ndarray) -> float:
    """Largest distance of a vertex of ``X`` from ``V`` moved rigidly onto it, one best rotation and translation
    per mesh component (least squares, no reflection).

    Handles that leave a rotation free (two single vertices, say: the axis through them) let the solve turn
    a component rigidly from float32 round-off of the rotation fits; that is not a deformation of the rest
    shape, so it is not counted.

    Parameters
    ----------
    V, X : (n, 3) float64
    F : (m, 3) int64

    Returns
    -------
    float
    """
    _, labels = vertex_components(F, len(V))
    scale = max(float(np.ptp(V, axis=0).max()), np.finfo(np.float64).tiny)  # unit size: P.T @ Q overflowed at 1e154
    worst = 0.0
    for c in np.unique(labels):
        mine = labels == c
        P, Q = (V[mine] - V[mine].mean(axis=0)) / scale, (X[mine] - X[mine].mean(axis=0)) / scale
        if not np.isfinite(Q).all():
            return np.inf
        U, _, Wt = np.linalg.svd(P.T @ Q)
        R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt))]) @ Wt
        worst = max(worst, float(np.linalg.norm(P @ R - Q, axis=1).max()))
    return worst * scale


class ArapSolver:
    """libigl ARAP (cotangent weights) with fixed constrained vertices, run to convergence.

    Parameters
    ----------
    V : (n, 3) float64
        Rest shape.
    F : (m, 3) int64
    b : (k,) int64
        Constrained vertices, distinct; every mesh component needs one.
    options : SolverOptions
    energy : {"spokes", "spokes-and-rims", "volumetric"}
        libigl's energy (:data:`ARAP_ENERGIES`); ``"volumetric"`` fills the closed surface with tetrahedra first
        (:func:`njf.tetmesh.tetrahedralize`).

    Attributes
    ----------
    nodes : (N, 3) float64
        The rest positions of what is solved: ``V``, then the interior nodes of the volumetric energy.
    elements : (m, 3) or (t, 4) int64
        ``F``, or the volumetric energy's tetrahedra.
    """

    def __init__(self, V: np.ndarray, F: np.ndarray, b: np.ndarray, options: SolverOptions, energy: str = "spokes"):
        _check_constrained(F, len(V), b)
        self.b, self.options, self.energy_type = b, options, energy
        self._n = len(V)
        if energy == "volumetric":
            from .tetmesh import tetrahedralize

            self.nodes, self.elements = tetrahedralize(V, F)
            # each interior node starts displaced as its nearest surface vertex is (a pose's skinned guess carries
            # into the volume; a handle problem's rest guess leaves it at rest)
            self._nearest = cKDTree(V).query(self.nodes[self._n:])[1]
        else:
            self.nodes, self.elements = np.asarray(V, dtype=np.float64), F
        E = self.elements
        self._data = igl.ARAPData()
        self._data.energy = ARAP_ENERGIES[energy]
        self._data.max_iter = 1
        igl.arap_precomputation(self.nodes, E, 3, b.astype(np.int32), self._data)
        # The energy's terms w ||(U[a] - U[c]) - R_owner (V[a] - V[c])||^2: each directed edge of a vertex (its
        # spokes); with the rims each edge of each triangle for each of its three corners, weighted by half the
        # cotangent of the angle it faces; for tetrahedra the six edges of each, owned by the tetrahedron and
        # weighted by its cotangent entries: as libigl's covariance_scatter_matrix sums them.
        if energy == "spokes":
            L = igl.cotmatrix(V, F).tocoo()
            off = L.row != L.col
            owner, a, c, self._w = L.row[off], L.row[off], L.col[off], L.data[off]
        elif energy == "volumetric":
            owner = np.repeat(np.arange(len(E)), len(_TET_EDGES))
            a, c = E[:, _TET_EDGES[:, 0]].ravel(), E[:, _TET_EDGES[:, 1]].ravel()
            self._w = igl.cotmatrix_entries(self.nodes, E).ravel()
        else:
            C = igl.cotmatrix_entries(V, F)  # (m, 3): the edge opposite each corner
            ea, ec = F[:, [1, 2, 0]], F[:, [2, 0, 1]]
            owner = np.repeat(F, 3, axis=1).ravel()  # per triangle: each corner three times, once per edge
            a, c, self._w = np.tile(ea, 3).ravel(), np.tile(ec, 3).ravel(), np.tile(C, 3).ravel()
        self._owner, self._a, self._c = owner, a, c
        self._rest = self.nodes[a] - self.nodes[c]  # (e, 3)
        e, self._owners = len(a), len(E) if energy == "volumetric" else self._n
        # The energy as quadratic forms of the nodes: with G (e, N) the terms' edge differences (s = G U), row
        # d * o + i of (scatter @ G) U is row d of owner i's covariance sum w r s^T over its terms (o owners, the
        # stacking igl.fit_rotations reads), and G^T W G gives sum w ||s||^2.
        G = sp.csr_matrix((np.r_[np.ones(e), -np.ones(e)], (np.r_[np.arange(e), np.arange(e)], np.r_[a, c])),
                          shape=(e, len(self.nodes)))
        scatter = sp.csr_matrix(((self._w * self._rest.T).ravel(),
                                 ((np.arange(3)[:, None] * self._owners + owner).ravel(), np.tile(np.arange(e), 3))),
                                shape=(3 * self._owners, e))
        self._covariance, self._spokes_form = (scatter @ G).tocsr(), (G.T @ sp.diags(self._w) @ G).tocsr()
        rest2 = np.sum(self._rest**2, axis=1)
        self._rest_energy, self._floor = float(self._w @ rest2), ENERGY_FLOOR * float(np.abs(self._w) @ rest2)

    def negative_edges(self) -> int:
        """How many edges (undirected) have a negative weight in a term of the energy: where the spokes sum two
        cotangents, the rims and the tetrahedra take each element's own."""
        return len(np.unique(np.sort(np.stack([self._a, self._c], axis=1)[self._w < 0], axis=1), axis=0))

    def energy(self, U: np.ndarray) -> float:
        """The ARAP energy of ``U`` (N, 3) (every node of :attr:`nodes`) with best-fit rotations."""
        # sum w ||s - R r||^2 = sum w ||s||^2 + sum w ||r||^2 - 2 sum_i tr(R_i S_i), S_i = sum w r s^T the owner's
        # covariance, both from U by a sparse product: no term's spoke or rotation is formed (an iteration on the
        # coarse critter's tetrahedra took 15.5 ms with the residuals formed, 11.2 ms so; the same samples bit for
        # bit). The cancellation's rounding, about 1e-16 of the rest energy, is far below the convergence test's
        # floor (ENERGY_FLOOR of it).
        S = (self._covariance @ U).reshape(3, self._owners, 3)  # S[d, i, j] = (S_i)[d, j]
        R = igl.fit_rotations(S.reshape(-1, 3)).reshape(3, self._owners, 3)  # R[a, i, b] = (R_i)[a, b]
        quadratic = float(np.sum(U * (self._spokes_form @ U)))
        return max(quadratic + self._rest_energy - 2.0 * float(np.einsum("aib,bia->", R, S)), 0.0)

    def _start(self, bc: np.ndarray, U0: np.ndarray) -> np.ndarray:
        """Every node's start, (N, 3): ``U0`` (n, 3), each interior node moved as its nearest surface vertex is, or
        a whole ``U0`` (N, 3) (a :attr:`Solution.state`); then ``U[b] = bc``."""
        U = np.array(U0, dtype=np.float64)
        if len(U) == self._n < len(self.nodes):
            U = np.concatenate([U, self.nodes[self._n:] + (U - self.nodes[:self._n])[self._nearest]])
        U[self.b] = bc
        return U

    def iterate(self, bc: np.ndarray, U0: np.ndarray, iterations: int) -> np.ndarray:
        """``iterations`` ARAP iterations from ``U0`` (n, 3) or (N, 3) with ``U[b] = bc`` (k, 3), whether or not
        the energy settles before; returns the surface's (n, 3)."""
        U = self._start(bc, U0)
        self._data.max_iter = iterations
        try:
            return igl.arap_solve(bc, self._data, U)[:self._n]
        finally:
            self._data.max_iter = 1

    def solve(self, bc: np.ndarray, U0: np.ndarray, max_iterations: int | None = None) -> Solution:
        """Iterate ARAP from ``U0`` (n, 3), or a previous :attr:`Solution.state` (N, 3), with ``U[b] = bc``
        (k, 3) until converged or capped (at ``max_iterations``, default the options')."""
        U = self._start(bc, U0)
        energy, rel = self.energy(U), np.nan
        cap = self.options.max_iterations if max_iterations is None else max_iterations
        for k in range(1, cap + 1):
            U = igl.arap_solve(bc, self._data, U)
            previous, energy = energy, self.energy(U)
            if not np.isfinite(energy):
                return Solution(U[:self._n], k, np.nan, energy, False, U)
            rel = abs(previous - energy) / max(previous, self._floor)
            if rel < self.options.tolerance:
                return Solution(U[:self._n], k, rel, energy, True, U)
        return Solution(U[:self._n], cap, rel, energy, False, U)


# --------------------------------------------------------------------------
# Handle problems
# --------------------------------------------------------------------------

def check_regions(regions, n: int, what: str) -> dict[str, np.ndarray]:
    """Validate handle regions: a non-empty mapping of names to disjoint, non-empty vertex index lists.

    Parameters
    ----------
    regions : mapping of str to sequence of int
    n : int
        Number of mesh vertices.
    what : str
        Where the regions came from, for messages.

    Returns
    -------
    dict of str to (k,) int64 ndarray
        In the given order.
    """
    if not isinstance(regions, dict) or not regions:
        raise OptionsError(f"{what}: expected a non-empty mapping of handle names to vertex index lists")
    out = {}
    for name, idx in regions.items():
        if not is_name(name):
            raise OptionsError(f"{what}: handle names must be 1 to {MAX_NAME} printable characters, got {name!r}")
        ok = (isinstance(idx, (list, tuple, np.ndarray)) and len(idx) > 0
              and all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) for i in idx))
        if not ok:
            raise OptionsError(f"{what}: handle {name!r} must be a non-empty list of vertex indices")
        if not all(0 <= i < n for i in idx):  # before the int64 conversion, which overflows on huge ones
            raise OptionsError(f"{what}: handle {name!r} has vertex indices outside 0..{n - 1}")
        idx = np.asarray(idx, dtype=np.int64)
        out[str(name)] = idx
    every = np.concatenate(list(out.values()))
    if len(np.unique(every)) != len(every):
        raise OptionsError(f"{what}: a vertex is listed twice (handle regions must be disjoint)")
    return out


def parse_handles(text: str, n: int) -> dict[str, np.ndarray]:
    """``--handles``: a JSON file, or an inline JSON object, mapping handle names to vertex index lists."""
    inline = text.strip().startswith(("{", "[")) or text.strip() == "null"  # a list or null is refused below
    if not inline:
        return check_regions(read_json(text, OptionsError, f"--handles {text}"), n, f"--handles {text}")
    try:
        regions = parse_json(text)
    except ValueError as err:
        raise OptionsError(f"--handles: not readable JSON ({' '.join(str(err).split())})") from None
    return check_regions(regions, n, "--handles")


class HandleProblem:
    """The ``arap`` generator: handle regions translated rigidly, ``z`` their target centroids.

    Parameters
    ----------
    V : (n, 3) float64
    regions : dict of str to (k_h,) int64
        Disjoint handle regions, in ``z`` order (see :func:`check_regions`).
    max_displacement : float
        Ball radius of the displacements, as a fraction of the bounding-box diagonal.

    Attributes
    ----------
    kind : str
        ``"arap"``.
    b : (k,) int64
        Constrained vertices: the regions concatenated.
    rest : (h, 3) float64
        Region centroids.
    """

    kind = "arap"

    def __init__(self, V: np.ndarray, regions: dict[str, np.ndarray], max_displacement: float):
        self._V, self._regions = V, regions
        self._sizes = [len(r) for r in regions.values()]
        self.b = np.concatenate(list(regions.values()))
        self.rest = np.array([V[r].mean(axis=0) for r in regions.values()])
        self._radius = max_displacement * bbox_diagonal(V)

    @property
    def z_spec(self) -> dict:
        """The ``"z"`` entry of ``dataset.json``."""
        return {"kind": "handles", "handles": [{"name": name, "rest": c.tolist(), "region": r.tolist()}
                                               for (name, r), c in zip(self._regions.items(), self.rest)]}

    def sample_z(self, rng: np.random.Generator) -> np.ndarray:
        """(3h,) targets: each centroid plus a vector uniform in the ball of radius ``max_displacement * diag``."""
        direction = rng.normal(size=self.rest.shape)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        length = self._radius * rng.random(len(self.rest)) ** (1.0 / 3.0)
        return (self.rest + length[:, None] * direction).ravel()

    @property
    def rest_z(self) -> np.ndarray:
        """(3h,) the code of every handle at rest."""
        return self.rest.ravel()

    def constraints(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Targets ``bc`` (k, 3) of :attr:`b` for ``z`` (3h,), and the initial guess (the rest shape)."""
        shift = np.asarray(z, dtype=np.float64).reshape(-1, 3) - self.rest
        return self._V[self.b] + np.repeat(shift, self._sizes, axis=0), self._V


# --------------------------------------------------------------------------
# Pose problems
# --------------------------------------------------------------------------

@functools.cache
def _skeleton() -> tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]:
    """Names, heads (B, 3), tails (B, 3) and parent indices (B,) (-1: root) of the critter's bones."""
    from .shapes import CRITTER_SKELETON

    names = tuple(bone["name"] for bone in CRITTER_SKELETON)
    heads = np.array([bone["head"] for bone in CRITTER_SKELETON], dtype=np.float64)
    tails = np.array([bone["tail"] for bone in CRITTER_SKELETON], dtype=np.float64)
    parents = np.array([-1 if bone["parent"] is None else names.index(bone["parent"]) for bone in CRITTER_SKELETON])
    return names, heads, tails, parents


def _rotations(axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rodrigues: rotations (p, 3, 3) by ``angles`` (p,) about unit ``axes`` (p, 3)."""
    K = np.zeros((len(axes), 3, 3))
    K[:, [2, 0, 1], [1, 2, 0]] = axes
    K[:, [1, 2, 0], [2, 0, 1]] = -axes
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def bone_transforms(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics of the critter: each bone's rigid transform ``x -> R x + t``.

    Parameters
    ----------
    pose : (p,) float
        Angles in radians, in :data:`POSE_PARAMETERS` order.

    Returns
    -------
    R : (B, 3, 3) float64
    t : (B, 3) float64
        For the bones of :data:`njf.shapes.CRITTER_SKELETON`, in its order.
    """
    names, heads, _, parents = _skeleton()
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (len(POSE_PARAMETERS),):
        raise OptionsError(f"bone_transforms: pose has shape {pose.shape}, expected ({len(POSE_PARAMETERS)},)")
    local = np.tile(np.eye(3), (len(names), 1, 1))
    turns = _rotations(np.array([p["axis"] for p in POSE_PARAMETERS]), pose)
    for param, turn in zip(POSE_PARAMETERS, turns):
        bone = names.index(param["bone"])
        local[bone] = local[bone] @ turn
    R, t = np.empty_like(local), np.empty((len(names), 3))
    for b, parent in enumerate(parents):
        Rp, tp = (R[parent], t[parent]) if parent >= 0 else (np.eye(3), np.zeros(3))
        R[b] = Rp @ local[b]
        t[b] = Rp @ (heads[b] - local[b] @ heads[b]) + tp
    return R, t


def _segment_distances(P: np.ndarray, heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """(n, B) distances of points ``P`` (n, 3) to the segments ``heads[b]``--``tails[b]`` (B, 3)."""
    d = tails - heads
    s = np.clip(np.einsum("nbk,bk->nb", P[:, None] - heads, d) / np.sum(d * d, axis=1), 0.0, 1.0)
    return np.linalg.norm(P[:, None] - heads - s[..., None] * d, axis=2)


def bone_cores(V: np.ndarray, radius: float, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Assign vertices to the critter's bones; the cores move rigidly with their bone.

    A vertex's bone is the one whose segment is nearest. It is in that bone's
    core when the distance is at most ``radius`` and every other bone is at
    least ``gap`` farther, which leaves a free band around each joint for
    ARAP to bend.

    Parameters
    ----------
    V : (n, 3) float
        A critter mesh (:func:`njf.shapes.critter`, any resolution).
    radius, gap : float

    Returns
    -------
    nearest : (n,) int64
        Bone index of each vertex (:data:`njf.shapes.CRITTER_SKELETON` order).
    core : (n,) bool

    Raises
    ------
    MeshError
        If ``V`` is not on the critter's surface (:func:`njf.shapes.require_critter`), or some bone has no
        core vertex.
    """
    from .shapes import require_critter

    names, heads, tails, _ = _skeleton()
    dist = _segment_distances(require_critter(V, "pose"), heads, tails)
    two = np.partition(dist, 1, axis=1)[:, :2]
    nearest = np.argmin(dist, axis=1)
    core = (two[:, 0] <= radius) & (two[:, 1] - two[:, 0] >= gap)
    empty = [names[b] for b in range(len(names)) if not np.any(core & (nearest == b))]
    if empty:
        raise MeshError(f"pose: no core vertex (within {radius} and {gap} clear of other bones) for bone(s) "
                        f"{', '.join(empty)}; is this the critter mesh?")
    return nearest, core


class PoseProblem:
    """The ``pose`` generator: bone cores moved by forward kinematics, ``z`` the joint angles.

    Parameters
    ----------
    V : (n, 3) float64
        A critter mesh.
    core_radius, core_gap : float
        See :func:`bone_cores`.

    Attributes
    ----------
    kind : str
        ``"pose"``.
    b : (k,) int64
        Core vertices, sorted.
    """

    kind = "pose"

    def __init__(self, V: np.ndarray, core_radius: float, core_gap: float):
        self._V = V
        self._nearest, core = bone_cores(V, core_radius, core_gap)
        self.b = np.flatnonzero(core)
        self._lo = np.radians([p["min_deg"] for p in POSE_PARAMETERS])
        self._hi = np.radians([p["max_deg"] for p in POSE_PARAMETERS])

    @property
    def z_spec(self) -> dict:
        """The ``"z"`` entry of ``dataset.json``."""
        return {"kind": "pose", "parameters": [{"name": p["name"], "min": lo, "max": hi, "default": 0.0}
                                               for p, lo, hi in zip(POSE_PARAMETERS, self._lo, self._hi)]}

    def sample_z(self, rng: np.random.Generator) -> np.ndarray:
        """(p,) angles, each uniform in its range."""
        return rng.uniform(self._lo, self._hi)

    @property
    def rest_z(self) -> np.ndarray:
        """(p,) the rest pose: every angle at its default, 0."""
        return np.zeros(len(self._lo))

    def constraints(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Targets ``bc`` (k, 3) of :attr:`b` for pose ``z``, and the initial guess: every vertex with its bone."""
        R, t = bone_transforms(z)
        U0 = np.einsum("nab,nb->na", R[self._nearest], self._V) + t[self._nearest]
        return U0[self.b], U0


# --------------------------------------------------------------------------
# The data set folder
# --------------------------------------------------------------------------

def _input_mesh(mesh: str | None, resolution: str | None) -> tuple[np.ndarray, np.ndarray, str]:
    """The requested mesh and a label for ``params``: a file, or the procedural critter."""
    if mesh is not None:
        if resolution is not None:
            raise OptionsError("generate: give --mesh or --resolution, not both")
        V, F, _, _ = load_checked(mesh)
        return V, F, Path(mesh).name
    from .shapes import critter

    resolution = resolution or "coarse"
    V, F = critter(resolution)
    # Deliberately rounded to 8 decimals, as trimesh's OBJ export wrote source.obj before the mesh writer was
    # made exact: every shipped model's data set still regenerates bit for bit (samples, mesh hash) from its
    # recorded identity, so `eval --split val` and `train --init` on a regenerated set work as documented.
    return np.char.mod("%.8f", V).astype(np.float64), F, f"critter:{resolution}"


def _write_source(out: Path, V0: np.ndarray, F0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Write ``source.obj`` (kept once ``dataset.json`` claims the folder); return the mesh read back.

    Generating from the read-back arrays makes every sample consistent with
    what :meth:`njf.dataset.Dataset.source` returns, bit for bit. Before
    ``dataset.json`` exists the file is provisional (a failed start may have
    left it) and is rewritten; writers of one mesh write identical files.
    """
    from .shapes import save_mesh

    path = out / ds.SOURCE_FILE
    if not (path.exists() and (out / ds.SPEC_FILE).exists()):
        save_mesh(path, V0, F0)
    V, F, _, _ = load_checked(path)
    tol = _SOURCE_ATOL + _SOURCE_RTOL * bbox_diagonal(V0)
    if not (np.array_equal(F, F0) and V.shape == V0.shape and np.abs(V - V0).max() <= tol):
        raise ds.DatasetError(f"{path}: holds a different mesh than the one requested; use another --out folder")
    return V, F


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two JSON objects."""
    out = []
    for key in dict.fromkeys([*old, *new]):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(prefix + key)
    return out


def _write_spec(out: Path, spec: dict) -> None:
    """Write ``dataset.json`` unless present, then check that the folder holds exactly ``spec``.

    The file is only created, never replaced (:func:`njf.atomic.atomic_path`'s ``exclusive``), so of two
    runs started at once with different settings, one fails instead of both mixing samples: with a check
    for the file before writing it, both could pass the check (1 of 15 tries, every try with a slow file
    system), and each read back its own file before the other replaced it.
    """
    path = out / ds.SPEC_FILE
    ds.write_json(path, spec, exclusive=True)
    differ = _differences(ds.comparable(ds.read_spec(path)), ds.comparable(json.loads(json.dumps(spec))))
    if differ:
        raise ds.DatasetError(f"{path}: holds a data set of another {', '.join(differ)}; "
                              "use another --out folder or the same settings")


def _check_folder(out: Path) -> None:
    """Refuse, before anything is written, an ``out`` that holds something other than an NJF data set (or the
    start of one: its source mesh and samples folder, written before its ``dataset.json``).

    A folder of other files got the generator's ``source.obj``, ``manifest.json`` and ``samples/`` among them
    (an unrelated ``manifest.json`` was replaced); a foreign ``dataset.json`` was refused after ``samples/``
    had been created.

    Raises
    ------
    njf.dataset.DatasetError
    """
    if out.exists() and not out.is_dir():
        raise ds.DatasetError(f"{out}: exists and is not a folder")
    if (out / ds.SPEC_FILE).exists():
        ds.read_spec(out / ds.SPEC_FILE)
    elif out.is_dir():
        started = {ds.SOURCE_FILE, ds.SAMPLES_DIR}
        other = sorted(p.name for p in out.iterdir() if p.name not in started and not p.name.startswith("."))
        if other:
            raise ds.DatasetError(f"{out}: a folder of other files ({', '.join(other[:3])}"
                                  f"{', ...' if len(other) > 3 else ''}), not a data set (no {ds.SPEC_FILE}); "
                                  f"use a new or empty --out folder")


def _make_folder(out: Path) -> None:
    """Create ``out/samples`` if needed (``out`` passed :func:`_check_folder`)."""
    try:
        (out / ds.SAMPLES_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as err:  # a read-only parent, a file where a folder should be
        reason = file_in_the_way(out / ds.SAMPLES_DIR) or err.strerror or err
        raise ds.DatasetError(f"{out}: cannot create the data set folder ({reason})") from None


def _remove_stale_temporaries(samples: Path, shard: tuple[int, int]) -> None:
    """Delete temporary files of interrupted writes of this shard's samples."""
    pattern = re.compile(r"\.(\d{6,})\..*\.tmp")
    for name in os.listdir(samples):
        match = pattern.fullmatch(name)
        if match and int(match[1]) % shard[1] == shard[0]:
            (samples / name).unlink(missing_ok=True)


@dataclass(frozen=True, eq=False)
class _Outcome:
    """One drawn and solved sample, before it is written.

    Attributes
    ----------
    arrays : dict or None
        What the job's ``write`` stores; None when dropped.
    dropped : str or None
        Why the sample was dropped.
    iterations : int
        Solver iterations (0 if no solve ran).
    rel_change : float
        Relative energy change of the last iteration (NaN if no solve ran).
    """

    arrays: dict | None
    dropped: str | None
    iterations: int
    rel_change: float


class _Job(Protocol):
    """What :func:`_run` needs of a generator: its ``dataset.json``, and how to make, write and check samples;
    and what :func:`generate` tells the user of it (``notes``)."""

    spec: dict
    notes: tuple[str, ...]

    def draw(self, rng: np.random.Generator) -> _Outcome:
        """Draw sample parameters from ``rng`` (its only randomness) and solve."""

    def write(self, path: Path, arrays: dict) -> None:
        """Write a finished sample's arrays atomically."""

    def check(self, path: Path) -> None:
        """Raise :class:`njf.dataset.DatasetError` unless ``path`` is a valid sample file."""


def _drop_reason(solution: Solution, F: np.ndarray, V: np.ndarray, tolerance: float) -> str | None:
    """Why a solution is unusable, or None."""
    if not np.isfinite(solution.X).all() or not np.isfinite(solution.energy):
        return f"non-finite positions after {solution.iterations} iterations"
    if not solution.converged:
        return (f"not converged: relative energy change {solution.rel_change:.3g} after "
                f"{solution.iterations} iterations (tolerance {tolerance:g})")
    flipped = int(inverted_3d(F, solution.X, V).sum())
    return f"{flipped} inverted triangle(s)" if flipped else None


class _ArapJob:
    """``arap`` and ``pose``: an ARAP solve of a drawn ``z`` on the source mesh.

    The solver (for the volumetric energy TetGen's tetrahedra too) is built at the first draw, unless one is given:
    a run whose samples are all done, or whose samples its ``--jobs`` workers compute, needs none.
    """

    def __init__(self, spec: dict, problem, options: ArapEnergyOptions, V: np.ndarray, F: np.ndarray,
                 solver: ArapSolver | None = None, note: str | None = None):
        self.spec, self._problem, self._options, self._V, self._F = spec, problem, options, V, F
        self._built = solver
        self.notes = () if note is None else (note,)
        self._z_dim = ds.z_dim(spec["z"])

    def _solver(self) -> ArapSolver:
        if self._built is None:
            self._built = ArapSolver(self._V, self._F, self._problem.b, self._options, self._options.energy)
        return self._built

    def draw(self, rng: np.random.Generator) -> _Outcome:
        z = self._problem.sample_z(rng)
        solution = self._solver().solve(*self._problem.constraints(z))
        reason = _drop_reason(solution, self._F, self._V, self._options.tolerance)
        arrays = None if reason else {"z": z, "X": solution.X, "iterations": solution.iterations,
                                      "rel_change": solution.rel_change, "energy": solution.energy}
        return _Outcome(arrays, reason, solution.iterations, solution.rel_change)

    def write(self, path: Path, arrays: dict) -> None:
        ds.write_sample(path, **arrays)

    def check(self, path: Path) -> None:
        ds.read_sample(path, self._z_dim, len(self._V))


def _problem(kind: str, V: np.ndarray, handles: str | None, mesh: str | None, options):
    """The :class:`HandleProblem` or :class:`PoseProblem` to generate."""
    if kind == "pose":
        try:
            return PoseProblem(V, options.core_radius, options.core_gap)
        except MeshError as err:
            raise MeshError(f"{mesh}: {err}" if mesh is not None else str(err)) from None
    if handles is not None:
        return HandleProblem(V, parse_handles(handles, len(V)), options.max_displacement)
    from .shapes import critter_handle_regions

    try:
        regions = critter_handle_regions(V)
    except MeshError as err:
        raise MeshError(f"{mesh}: give --handles (default handles exist only for the critter): {err}") from None
    return HandleProblem(V, regions, options.max_displacement)


def _arap_job(kind: str, out: Path, seed: int, count: int, mesh: str | None, handles: str | None,
              resolution: str | None, options: SolverOptions) -> _ArapJob:
    """Claim ``out`` (``source.obj`` and ``dataset.json``) and set up the ARAP solves of an ``arap`` or ``pose`` set."""
    V0, F0, label = _input_mesh(mesh, resolution)
    problem = _problem(kind, V0, handles, mesh, options)  # a mesh without handles is refused before any writing
    hash0 = mesh_hash(V0, F0)
    recorded = _recorded_energy(out, kind, hash0)
    if recorded is None:
        # A new set: refuse a mesh whose ground truth would be wrong, before writing anything.
        solver, note = check_rest_kept(V0, F0, problem, options, mesh or label)
        energy = solver.energy_type
    else:
        # Resuming a set of this mesh: its energy was chosen (and checked) when the set was made; the check took
        # 11 s at 100K triangles on every resume and every shard. Another explicit energy is refused below.
        energy = recorded if options.energy == "auto" else options.energy
        solver, note = None, None
    options = dataclasses.replace(options, energy=energy)
    _make_folder(out)
    # source.obj and dataset.json are claimed together, one run at a time (the others wait a moment): a run with
    # another mesh rewrote source.obj after the first had written it and before its dataset.json, so the first's
    # set held the other's mesh and was refused ever after.
    with held(out / ".claim.lock", str(out), wait=True):
        V, F = _write_source(out, V0, F0)
        same = np.array_equal(V, V0) and np.array_equal(F, F0)
        if not same:  # the samples use the read-back mesh exactly
            problem, solver = _problem(kind, V, handles, mesh, options), None
        spec = {"format": ds.FORMAT, "version": ds.VERSION, "kind": kind, "source": ds.SOURCE_FILE,
                "mesh_hash": hash0 if same else mesh_hash(V, F), "z": problem.z_spec,
                "params": {"mesh": label, **options.recorded()}, "seed": int(seed), "count": int(count)}
        _write_spec(out, spec)
    return _ArapJob(spec, problem, options, V, F, solver, note)


def _recorded_energy(out: Path, kind: str, hash_: str) -> str | None:
    """The ARAP energy of the ``kind`` data set of the mesh of :func:`njf.mesh.mesh_hash` ``hash_`` that ``out``
    holds already, or None (none there, or one of another kind or mesh: :func:`_write_spec` refuses those)."""
    path = out / ds.SPEC_FILE
    if not path.is_file():
        return None
    spec = ds.read_spec(path)
    if spec.get("kind") != kind or spec.get("mesh_hash") != hash_:
        return None
    energy = spec["params"].get("energy", "spokes")
    return energy if energy in ARAP_ENERGIES else None


def uv_sources(meshes: Sequence[str], target_faces: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The ``uv`` generator's source meshes as ``(label, V, F)``: the files, or else the procedural set.

    Parameters
    ----------
    meshes : sequence of str
        Mesh files (:func:`njf.mesh.load_checked`), labelled by file name, or by the path as given where
        two files share a name (every sample names its source by the label).
    target_faces : int
        Triangles of the procedural sources: critters ``"critter:N"`` at
        ``target_faces`` and ``4 * target_faces``, and each
        :data:`njf.shapes.PATCH_KINDS` as ``"patch:KIND:N"``.

    Raises
    ------
    OptionsError
        The same file given twice.
    """
    if meshes:
        resolved = [Path(path).resolve() for path in meshes]
        for k, path in enumerate(resolved):
            if path in resolved[:k]:
                raise OptionsError(f"generate uv: --mesh {meshes[k]} is given more than once")
        names = [Path(path).name for path in meshes]
        return [(name if names.count(name) == 1 else str(path), *load_checked(path)[:2])
                for name, path in zip(names, meshes)]
    from .shapes import PATCH_KINDS, critter, patch

    return [*((f"critter:{n}", *critter(target_faces=n)) for n in (target_faces, 4 * target_faces)),
            *((f"patch:{kind}:{target_faces}", *patch(kind, target_faces)) for kind in PATCH_KINDS)]


class _UvJob:
    """``uv``: a disk patch of a drawn source, seed and radius, with its SLIM map (:func:`njf.uvdata.uv_sample`)."""

    notes: tuple[str, ...] = ()

    def __init__(self, seed: int, count: int, meshes: Sequence[str], options: UvOptions):
        sources = uv_sources(meshes, options.target_faces)
        self._labels = [label for label, _, _ in sources]
        self._growers = [uvdata.PatchGrower(V, F, options.min_faces) for _, V, F in sources]
        self._options, self._features = options, FeatureOptions()
        self.spec = {"format": ds.FORMAT, "version": ds.VERSION, "kind": "uv",
                     "sources": [{"label": label, "hash": mesh_hash(V, F), "vertices": len(V), "faces": len(F)}
                                 for label, V, F in sources],
                     "z": {"kind": "pointnet", "points": options.points,
                           "features": dataclasses.asdict(self._features)},
                     "params": dataclasses.asdict(options), "seed": int(seed), "count": int(count),
                     "alignment": ds.UV_ALIGNMENT}
        self._point_shape = ds.point_shape(self.spec["z"])

    def draw(self, rng: np.random.Generator) -> _Outcome:
        source = int(rng.integers(len(self._growers)))
        grower = self._growers[source]
        seed_face = int(rng.choice(len(grower.areas), p=grower.areas / grower.areas.sum()))
        radius = float(rng.uniform(self._options.min_radius, self._options.max_radius) * grower.diagonal)
        try:
            arrays = uvdata.uv_sample(grower, self._labels[source], seed_face, radius, rng, self._options,
                                      self._features)
        except (uvdata.PatchError, uvdata.SlimError) as err:
            return _Outcome(None, str(err), 0, np.nan)
        return _Outcome(arrays, None, arrays["iterations"], arrays["rel_change"])

    def write(self, path: Path, arrays: dict) -> None:
        ds.write_uv_sample(path, arrays)

    def check(self, path: Path) -> None:
        ds.read_uv_sample(path, self._point_shape)


def _finished(out: Path, k: int, job: _Job) -> bool:
    """True if sample ``k`` has a valid result or drop record; removes an invalid one."""
    for path, check in ((ds.sample_path(out, k), job.check), (ds.dropped_path(out, k), ds.read_dropped)):
        if path.exists():
            try:
                check(path)
                return True
            except ds.DatasetError:
                path.unlink(missing_ok=True)
    return False


def _compute_sample(out: Path, k: int, seed: int, job: _Job) -> dict:
    """Draw, solve and write sample ``k``; returns its record for the run summary."""
    start = time.perf_counter()
    outcome = job.draw(np.random.default_rng([seed, k]))
    if outcome.dropped:
        ds.write_dropped(ds.dropped_path(out, k), outcome.dropped)
    else:
        job.write(ds.sample_path(out, k), outcome.arrays)
    return {"index": k, "iterations": outcome.iterations, "rel_change": outcome.rel_change,
            "seconds": time.perf_counter() - start, "dropped": outcome.dropped}


def _run(out: Path, part: tuple[int, int], job: _Job, progress: bool, jobs: int = 1,
         recipe: tuple | None = None) -> list[dict]:
    """The loop every generator shares: claim the shard, compute its missing samples, write the manifest.

    The data set's kind, ``count`` and ``seed`` are those of ``job.spec``. With ``jobs`` > 1 the samples are
    computed by that many processes (:func:`njf.parallel.map_in_processes`), each making its own job from
    ``recipe``, the arguments of :func:`_claim`; this process holds the shard's locks for all of them.

    Returns
    -------
    list of dict
        The records of the samples computed, by index (see :func:`generate`); their
        number and the shard's size give the skipped ones.
    """
    from tqdm import tqdm

    samples = out / ds.SAMPLES_DIR
    with held(samples / f".shard-{part[0] + 1}-of-{part[1]}.lock", f"{out}: shard {part[0] + 1}/{part[1]}"), \
            shared(samples / ".running.lock") as alone:
        if alone:  # with another run on this set (any shard layout), a temporary file may be its live write
            _remove_stale_temporaries(samples, part)
        mine = range(part[0], job.spec["count"], part[1])
        todo = [k for k in mine if not _finished(out, k, job)]
        computed, dropped = [], 0
        with tqdm(total=len(mine), initial=len(mine) - len(todo), unit="sample", disable=not progress,
                  desc=f"generate {job.spec['kind']} {part[0] + 1}/{part[1]}") as bar:
            def record(r: dict) -> None:
                nonlocal dropped
                computed.append(r)
                if r["dropped"]:
                    dropped += 1
                    if progress:
                        bar.write(f"sample {r['index']} dropped: {r['dropped']}")
                bar.set_postfix(iterations=r["iterations"], dropped=dropped)
                bar.update()

            if jobs > 1 and len(todo) > 1:
                from .parallel import WorkerError, map_in_processes

                try:
                    map_in_processes(_claim, (out, *recipe), functools.partial(_compute_in_worker, out), todo,
                                     jobs, record)
                except WorkerError as err:
                    raise WorkerError(f"{out}: {err}; rerun to resume") from None
            else:
                for k in todo:
                    record(_compute_sample(out, k, job.spec["seed"], job))
        ds.write_json(out / ds.MANIFEST_FILE, ds.Dataset(out).manifest())
    return sorted(computed, key=lambda r: r["index"])


def _compute_in_worker(out: Path, job: _Job, k: int) -> dict:
    """:func:`_compute_sample` in a worker process of :func:`_run`."""
    return _compute_sample(out, k, job.spec["seed"], job)


def _claim(out: Path, kind: str, seed: int, count: int, meshes: list[str], handles: str | None,
           resolution: str | None, options: SolverOptions) -> _Job:
    """Claim ``out`` for a data set (its ``source.obj`` and ``dataset.json``, or check what is there) and set up
    its generator; a worker process of :func:`_run` calls it too, and then finds the set made."""
    if kind == "uv":
        job = _UvJob(seed, count, meshes, options)
        _make_folder(out)
        _write_spec(out, job.spec)
        return job
    return _arap_job(kind, out, seed, count, next(iter(meshes), None), handles, resolution, options)


def _options(kind: str, options) -> SolverOptions:
    """The generator's options from an options record, a mapping or None (defaults)."""
    if kind not in _OPTIONS:
        raise OptionsError(f"generate: unknown generator {kind!r}; valid generators are {', '.join(_OPTIONS)}")
    cls = _OPTIONS[kind]
    if isinstance(options, cls):
        return options
    if options is not None and not isinstance(options, Mapping):
        raise OptionsError(f"generate {kind}: options must be a {cls.__name__} or a mapping, "
                           f"got {type(options).__name__}")
    return options_from_dict(cls, options, f"generate {kind}")


def _mesh_list(mesh) -> list[str]:
    """``mesh`` (None, one path or a sequence of paths) as a list of paths."""
    if mesh is None:
        return []
    return [os.fspath(mesh)] if isinstance(mesh, (str, os.PathLike)) else [os.fspath(m) for m in mesh]


def generate(kind: str, out: str | os.PathLike, count: int, seed: int = 0, shard: str = "1/1",
             mesh: str | Sequence[str] | None = None, handles: str | None = None, resolution: str | None = None,
             options=None, progress: bool = True, jobs: int = 1) -> dict:
    """Generate (or resume) one shard of a data set; see the module docstring.

    Parameters
    ----------
    kind : {"arap", "pose", "uv"}
    out : path-like
        Data set folder (created if needed).
    count : int
        Total samples of the data set, indices ``0 .. count - 1``.
    seed : int
        Non-negative; sample ``k`` uses ``np.random.default_rng([seed, k])``.
    shard : str
        ``"i/n"``, 1-based.
    mesh : str or sequence of str, optional
        ``arap``, ``pose``: one mesh file; default the procedural critter.
        ``uv``: mesh files to grow patches on; default the procedural sources
        (:func:`uv_sources`).
    handles : str, optional
        ``arap`` only: JSON file or inline JSON ``{name: [vertex, ...]}``;
        default the critter's :func:`njf.shapes.critter_handle_regions`.
    resolution : str, optional
        ``arap``, ``pose``: critter resolution (default ``"coarse"``); not with ``mesh``.
    options : ArapOptions, PoseOptions, UvOptions or mapping, optional
        Generator options; a mapping is checked by :func:`njf.options.options_from_dict`.
    progress : bool
        Show a tqdm progress bar.
    jobs : int
        Processes that compute the shard's samples on this machine, 1 to :data:`MAX_JOBS`, at most as many as
        the cores this process may use (a note says so); the samples do not depend on it (sample ``k`` draws
        from its own generator).

    Returns
    -------
    dict
        ``shard`` ("i/n"), ``skipped`` (samples already done), ``computed``:
        per new sample ``{index, iterations, rel_change, seconds, dropped}``
        (``dropped``: the reason or None; ``uv`` patches that gave no disk
        have 0 iterations), ``seconds`` in all, and ``notes`` (lines to tell
        the user: the ARAP energy ``"auto"`` chose, when not the spokes).

    Raises
    ------
    NJFError
        Bad options or handles, unusable mesh, or a folder holding another data set.
    """
    options = _options(kind, options)
    _require(isinstance(count, (int, np.integer)) and 1 <= count <= ds.MAX_COUNT, f"generate {kind}",
             f"count must be an integer from 1 to {ds.MAX_COUNT:,}, got {count!r}")
    _require(isinstance(seed, (int, np.integer)) and seed >= 0, f"generate {kind}",
             f"seed must be an integer >= 0, got {seed!r}")
    part = parse_shard(shard)
    meshes = _mesh_list(mesh)
    if kind == "uv" and (handles is not None or resolution is not None):
        raise OptionsError("generate uv: --handles and --resolution apply to arap and pose only")
    if kind != "uv" and len(meshes) > 1:
        raise OptionsError(f"generate {kind}: give one --mesh, got {len(meshes)}")
    if kind == "pose" and handles is not None:
        raise OptionsError("generate pose: --handles applies to arap only")
    _require(isinstance(jobs, (int, np.integer)) and 1 <= jobs <= MAX_JOBS, f"generate {kind}",
             f"jobs must be an integer from 1 to {MAX_JOBS}, got {jobs!r}")
    start = time.perf_counter()
    out = Path(out)
    _check_folder(out)
    recipe = (kind, int(seed), int(count), meshes, handles, resolution, options)
    job = _claim(out, *recipe)
    cores, notes = usable_cores(), job.notes
    if jobs > cores:  # more processes than cores only add their memory
        notes += (f"--jobs {jobs} is more than the {cores} core{'s' * (cores > 1)} this run may use; "
                  f"{cores} worker{'s' * (cores > 1)} ran",)
    computed = _run(out, part, job, progress, min(int(jobs), cores), recipe)
    n_mine = len(range(part[0], count, part[1]))
    return {"shard": f"{part[0] + 1}/{part[1]}", "skipped": n_mine - len(computed), "computed": computed,
            "seconds": time.perf_counter() - start, "notes": notes}


# --------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------

_OPTION_HELP = {
    "max_iterations": "ARAP iteration cap; unconverged samples are dropped",
    "tolerance": "stop when one iteration changes the ARAP energy by less than this, relatively",
    "max_displacement": "handle displacement radius, as a fraction of the bounding-box diagonal",
    "energy": "libigl's ARAP energy: spokes, spokes-and-rims (keeps the rest shape of meshes with obtuse "
              "triangles where the spokes do not), volumetric (the paper's §4.3: the closed surface filled with "
              "tetrahedra by TetGen, pip install tetgen), or auto: the spokes where they keep it, else the rims",
    "core_radius": "largest distance of a bone's rigid core from the bone (mesh units)",
    "core_gap": "a core vertex is this much closer to its bone than to any other (mesh units)",
    "min_radius": "smallest patch radius, as a fraction of the source's bounding-box diagonal",
    "max_radius": "largest patch radius, as a fraction of the source's bounding-box diagonal",
    "target_faces": "triangles of the procedural sources (critters at 1x and 4x, patches); ignored with --mesh",
    "min_faces": "patches with fewer triangles are dropped",
    "points": "PointNet input points sampled on each patch",
    "max_projection_folds": "largest fraction of a patch's triangles its projection onto its plane may invert "
                            "(0: height fields over the plane only)",
}
_UV_OPTION_HELP = {
    "max_iterations": "SLIM iteration cap; unconverged samples are dropped",
    "tolerance": "stop when one SLIM iteration changes the symmetric Dirichlet energy by less than this, relatively",
}


def _summary_line(out: str, summary: dict) -> str:
    """One line for the terminal: what was computed, dropped and skipped, iterations and time."""
    done = summary["computed"]
    head = (f"{out}: shard {summary['shard']}: {len(done)} computed "
            f"({sum(r['dropped'] is not None for r in done)} dropped), {summary['skipped']} already done")
    if not done:
        return head
    kept = np.array([r["iterations"] for r in done if r["dropped"] is None])
    seconds = np.array([r["seconds"] for r in done])
    iterations = (f"; iterations median {np.median(kept):.0f} (min {kept.min()}, max {kept.max()})"
                  if len(kept) else "")
    return f"{head}{iterations}; {seconds.mean():.2f} s per sample, {summary['seconds']:.1f} s in all"


def _cmd_generate(args) -> int:
    """Run :func:`generate` from parsed arguments and print the summary line."""
    fields = [f.name for f in dataclasses.fields(_OPTIONS[args.generator])]
    options = {name: getattr(args, name) for name in fields if getattr(args, name) is not None}
    summary = generate(args.generator, args.out, args.count, seed=args.seed, shard=args.shard, mesh=args.mesh,
                       handles=getattr(args, "handles", None), resolution=getattr(args, "resolution", None),
                       options=options, progress=not args.quiet, jobs=args.jobs)
    for line in summary["notes"]:
        say(f"note: {line}", file=sys.stderr)
    say(_summary_line(args.out, summary))
    done = summary["computed"]
    if done and all(r["dropped"] is not None for r in done):  # it exited 0, and train said "no training samples"
        say(f"note: {args.out}: every sample this run computed was dropped (sample {done[0]['index']}: "
            f"{done[0]['dropped']}); see its samples/*.dropped.json", file=sys.stderr)
    return 0


def add_parser(subparsers) -> None:
    """Register ``generate {arap,pose,uv}`` on an ``argparse`` sub-parser collection.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        From ``parser.add_subparsers()``; the commands set ``func`` to a
        function of the parsed arguments that returns the exit status and
        raises :class:`NJFError` for user errors.
    """
    g = subparsers.add_parser("generate", help="generate ground truth for training: ARAP deformations, "
                                               "critter poses or SLIM UV maps of patches")
    kinds = g.add_subparsers(dest="generator", metavar="generator", required=True)
    helps = {"arap": "random handle displacements solved by ARAP (z: handle targets)",
             "pose": "random critter poses: bones by forward kinematics, the rest by ARAP (z: joint angles)",
             "uv": "disk patches grown on source meshes, parameterized by SLIM (z: PointNet points of the patch)"}
    for kind, cls in _OPTIONS.items():
        p = kinds.add_parser(kind, help=helps[kind], description=helps[kind])
        p.add_argument("--out", required=True, help="data set folder (created; rerun to resume)")
        p.add_argument("--count", type=int, default=100, help="samples in the whole data set (default 100)")
        p.add_argument("--seed", type=int, default=0, help="sample k draws from default_rng([seed, k]) (default 0)")
        p.add_argument("--shard", default="1/1", help="i/n, 1-based: compute samples k with k %% n == i-1")
        p.add_argument("--jobs", type=int, default=1,
                       help="processes computing this shard's samples on this machine (default 1)")
        if kind == "uv":
            p.add_argument("--mesh", action="append", help="mesh file to grow patches on; repeat for several "
                                                           "(default: procedural critters and patches)")
        else:
            p.add_argument("--resolution", help="critter resolution: coarse, medium, fine or huge (default coarse)")
            p.add_argument("--mesh", help="mesh file instead of the procedural critter")
        if kind == "arap":
            p.add_argument("--handles", help="JSON file or inline JSON {name: [vertex, ...]} "
                                             "(default: the critter's feet, head and tail)")
        helps_of = {**_OPTION_HELP, **(_UV_OPTION_HELP if kind == "uv" else {})}
        for f in dataclasses.fields(cls):
            default = f.default if isinstance(f.default, str) else f"{f.default:g}"
            p.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=None,
                           help=f"{helps_of[f.name]} (default {default})")
        p.add_argument("--quiet", action="store_true", help="no progress bar")
        p.set_defaults(func=_cmd_generate, generator=kind)

