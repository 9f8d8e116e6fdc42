"""Ground truth on demand: libigl ARAP run to convergence for the current handles or pose.

The solve is :class:`njf.datagen.ArapSolver`, the one the training data comes from
(the data's energy, spokes where none is recorded, cotangent weights; stop when one iteration changes the
energy by less than ``tolerance`` relatively), with the same constraints as the generators:

* handles: every region vertex moves rigidly by its handle's offset ``target - rest``
  (:class:`njf.datagen.HandleProblem`), the rest shape is the initial guess;
* pose: the critter's bone cores move with forward kinematics, every vertex starts
  with its nearest bone (:class:`njf.datagen.PoseProblem`).

To be cancellable it runs ``chunk`` iterations per call of ``ArapSolver.solve`` and
checks for cancellation in between. Each chunk restarts from the previous iterate
(every node of it: the volumetric energy's interior nodes too), whose energy is the previous chunk's last, so the
iterates and the stopping test are those of one uninterrupted solve.

libigl holds the GIL throughout its calls (measured at 100K triangles: 0.7 s for
``arap_precomputation``, 56 ms per ``arap_solve`` iteration), which would stall the
interface thread; :class:`GroundTruthProcess` therefore runs the solver in a child
process. This module imports neither torch nor polyscope, so the child starts quickly.
"""
from __future__ import annotations

import contextlib
import multiprocessing
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from njf.errors import NJFError

_POLL_SECONDS = 0.02


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """A converged (or capped) ARAP solution for one code.

    Attributes
    ----------
    z : (z_dim,) float64
        The code it solves for.
    X : (n, 3) float64
        Deformed vertices, in the world frame of the handle targets.
    iterations : int
    converged : bool
    seconds : float
    """

    z: np.ndarray
    X: np.ndarray
    iterations: int
    converged: bool
    seconds: float


@dataclass(frozen=True, eq=False)
class Problem:
    """What the ground truth of a scene needs, as plain arrays (it travels to the child process).

    Attributes
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    mode : {"handles", "pose"}
    regions : dict of str to (k,) int64
        Handle regions in ``z`` order (handles).
    rests : (h, 3) float64
        The model file's rest positions of the handles (handles).
    parameters : tuple of str
        Pose parameter names in ``z`` order (pose).
    options : njf.datagen.ArapEnergyOptions or njf.datagen.PoseOptions, optional
        The ARAP settings of the model's training data (:func:`njf.evaluate.ground_truth_options`): energy,
        tolerance, iteration cap and the bone cores; ``None``: the generators' defaults with the spokes energy.
    """

    V: np.ndarray
    F: np.ndarray
    mode: str
    regions: dict
    rests: np.ndarray
    parameters: tuple
    options: object = None

    @classmethod
    def of(cls, scene) -> "Problem":
        """The problem of an :class:`app.scene.Scene`."""
        return cls(scene.mesh.V, scene.mesh.F, scene.mode, scene.regions,
                   np.array([h.rest for h in scene.handles], dtype=np.float64).reshape(-1, 3),
                   tuple(p.name for p in scene.parameters), scene.ground_truth_options)


class GroundTruthSolver:
    """ARAP ground truth in this process; libigl's precomputation is done on first use.

    Parameters
    ----------
    problem : Problem
    chunk : int
        Iterations between cancellation checks.
    """

    def __init__(self, problem: Problem, chunk: int = 10):
        self.problem, self.chunk = problem, chunk
        self._constrained = None
        self._solver = None

    def close(self) -> None:
        """Nothing to release (the same interface as :class:`GroundTruthProcess`)."""

    def _setup(self) -> None:
        from njf.datagen import (POSE_PARAMETERS, ArapEnergyOptions, ArapSolver, HandleProblem, PoseOptions, PoseProblem,
                                 SolverOptions)

        p = self.problem
        if p.mode == "handles":
            opts = p.options or ArapEnergyOptions(energy="spokes")
            self._constrained = HandleProblem(p.V, p.regions, 0.0)
        else:
            if list(p.parameters) != [q["name"] for q in POSE_PARAMETERS]:
                raise NJFError("ground truth: only the critter's own pose parameters have an ARAP ground truth")
            opts = p.options or PoseOptions(energy="spokes")
            self._constrained = PoseProblem(p.V, opts.core_radius, opts.core_gap)
        self.tolerance, self.max_iterations = opts.tolerance, opts.max_iterations
        self._solver = ArapSolver(p.V, p.F, self._constrained.b, SolverOptions(self.chunk, self.tolerance), opts.energy)

    def _constraints(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Targets of the constrained vertices and the initial guess for the code ``z``."""
        if self.problem.mode == "handles":
            # HandleProblem offsets each region from its centroid on this mesh; the model's offsets are from the
            # rest positions in the model file (equal on the training mesh, close on another triangulation).
            offsets = z.reshape(-1, 3) - self.problem.rests
            return self._constrained.constraints((self._constrained.rest + offsets).ravel())
        return self._constrained.constraints(z)

    def solve(self, z, cancelled: Callable[[], bool] = lambda: False) -> GroundTruth | None:
        """Iterate ARAP for ``z`` until converged, capped, or ``cancelled()`` (then ``None``).

        Raises
        ------
        NJFError
            A pose model whose parameters are not the critter's, a mesh ARAP cannot solve,
            or an energy that became non-finite.
        """
        t = time.perf_counter()
        if self._solver is None:
            self._setup()
        z = np.array(z, dtype=np.float64)
        bc, U = self._constraints(z)
        iterations = 0
        while not cancelled():  # chunks of at most ``chunk`` iterations, the last one cut at the cap
            solution = self._solver.solve(bc, U, min(self.chunk, self.max_iterations - iterations))
            U, iterations = solution.state, iterations + solution.iterations
            if not np.isfinite(solution.energy):
                raise NJFError(f"ground truth: ARAP diverged after {iterations} iterations")
            if solution.converged or iterations >= self.max_iterations:
                return GroundTruth(z, solution.X, iterations, solution.converged, time.perf_counter() - t)
        return None


def _serve(conn, wanted, problem: Problem, chunk: int) -> None:
    """The child process: solve each ``(request, z)`` received while ``wanted`` still names it."""
    from .worker import error_line

    solver = GroundTruthSolver(problem, chunk)
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if message is None:
            return
        request, z = message
        try:
            conn.send((request, solver.solve(z, lambda: wanted.value != request), None))
        except Exception as err:  # noqa: BLE001 - reported to the parent as one line
            conn.send((request, None, error_line(err)))


class GroundTruthProcess:
    """:class:`GroundTruthSolver` in a child process, with the same ``solve(z, cancelled)``.

    The child starts on the first :meth:`solve` (about a second: numpy, scipy, libigl).

    Parameters
    ----------
    problem : Problem
    chunk : int
    """

    def __init__(self, problem: Problem, chunk: int = 10):
        self.problem, self.chunk = problem, chunk
        self._process = None
        self._closed = False
        self._request = 0
        self._lock = threading.Lock()  # the pipe is shared by solve (worker thread) and close (any thread)

    def _start(self) -> None:
        ctx = multiprocessing.get_context("spawn")  # no fork of a process holding torch's threads
        self._conn, child = ctx.Pipe()
        self._wanted = ctx.Value("q", 0, lock=False)
        self._process = ctx.Process(target=_serve, args=(child, self._wanted, self.problem, self.chunk),
                                    name="njf-arap", daemon=True)
        self._process.start()
        child.close()

    def solve(self, z, cancelled: Callable[[], bool] = lambda: False) -> GroundTruth | None:
        """Solve in the child; ``None`` as soon as ``cancelled()`` or :meth:`close` (the child drops the work), and
        at once after :meth:`close` (a solve taken up after it started a child no one would close)."""
        with self._lock:
            if self._closed:
                return None
            if self._process is None:
                self._start()
            self._request += 1
            request = self._wanted.value = self._request
            self._conn.send((request, np.asarray(z, dtype=np.float64)))
        while True:
            if cancelled():
                self._wanted.value = 0
                return None
            with self._lock:
                if self._process is None:
                    return None
                if self._conn.poll(_POLL_SECONDS):
                    answer, value, error = self._conn.recv()
                    if answer != request:
                        continue  # a cancelled request's late answer
                    if error is not None:
                        raise NJFError(error)
                    return value
                if not self._process.is_alive():
                    raise NJFError(f"ground truth: the ARAP process ended (exit code {self._process.exitcode})")

    def close(self) -> None:
        """Stop the child process (a solve under way returns ``None``, and later ones do at once)."""
        with self._lock:
            self._closed = True
            if self._process is None:
                return
            self._wanted.value = 0
            with contextlib.suppress(BrokenPipeError, OSError):
                self._conn.send(None)
            process, self._process = self._process, None
        process.join(timeout=2.0)
        if process.is_alive():
            process.terminate()
