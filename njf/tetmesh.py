"""Tetrahedral meshes of a closed surface's interior, for volumetric ARAP (the paper's §4.3 ground truth).

:func:`tetrahedralize` fills a closed, manifold, consistently oriented triangle mesh with tetrahedra by
TetGen (the optional ``tetgen`` package: ``pip install -e ".[volumetric]"``) with the surface kept as it is: its
vertices are the first nodes, unchanged and in order, its triangles are faces of the tetrahedra (TetGen's ``Y``:
no Steiner point on the surface), and interior nodes are added until every tetrahedron's radius-edge ratio is at
most 1.5 (``q1.5``).

TetGen runs in a child process: on a self-intersecting surface it corrupts its heap and aborts (measured, tetgen
0.8.4: ``malloc(): invalid size``), which in-process would take the viewer or a generator down with it. The child's
failure is one :class:`~njf.errors.MeshError` line.
"""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from .errors import MeshError, NJFError
from .mesh import counted, validate_mesh

#: TetGen's switches: a piecewise linear complex (``p``), radius-edge ratio at most 1.5 (``q1.5``), the surface's
#: triangles not split (``Y``), quiet (``Q``).
SWITCHES = "pq1.5YQ"
#: Seconds TetGen may take (the 100K-triangle critter: 1.5 s).
TIMEOUT = 600.0
INSTALL = 'the tetgen package (pip install tetgen, or pip install -e ".[volumetric]" in the checkout)'


def require_tetgen() -> None:
    """Raise :class:`~njf.errors.NJFError` naming what installs TetGen when its package is missing."""
    if importlib.util.find_spec("tetgen") is None:
        raise NJFError(f"volumetric ARAP needs {INSTALL}")


def tetrahedralize(V: np.ndarray, F: np.ndarray, name: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The surface ``V, F`` filled with tetrahedra, the surface unchanged.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
        Closed, manifold and consistently oriented (every edge in two triangles, once each way).
    name : str, optional
        The mesh, to begin messages with (``"name: ..."``).

    Returns
    -------
    nodes : (N, 3) float64
        ``nodes[:n]`` is ``V`` exactly; the rest are interior nodes.
    T : (t, 4) int64
        Positively oriented tetrahedra.

    Raises
    ------
    NJFError
        The tetgen package is not installed.
    MeshError
        A surface that does not enclose a volume, or one TetGen fails on (a self-intersecting one, usually).
    """
    V, F = np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)
    at = f"{name}: " if name else ""
    report = validate_mesh(V, F, name or "mesh")
    problems = [counted(k, what) for k, what in ((report.boundary_loops, "boundary loop"),
                                                 (report.nonmanifold_edges, "non-manifold edge"),
                                                 (report.inconsistent_orientation, "inconsistently oriented edge"))
                if k]
    if problems:
        raise MeshError(f"{at}volumetric ARAP needs a closed surface to fill with tetrahedra; it has "
                        f"{', '.join(problems)}")
    require_tetgen()
    with tempfile.TemporaryDirectory(prefix="njf-tetgen-") as tmp:
        given, made = Path(tmp) / "surface.npz", Path(tmp) / "tets.npz"
        np.savez(given, V=V, F=F)
        try:
            # in the temporary folder: TetGen leaves tetgen-tmpfile_skipped.* files in the working directory; the
            # package is found from its own folder (a checkout run without installing)
            here = str(Path(__file__).resolve().parent.parent)
            env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))}
            run = subprocess.run([sys.executable, "-m", __name__, str(given), str(made)], capture_output=True,
                                 text=True, timeout=TIMEOUT, cwd=tmp, env=env)
        except subprocess.TimeoutExpired:
            raise MeshError(f"{at}TetGen did not fill this surface with tetrahedra in {TIMEOUT:g} s") from None
        if run.returncode != 0 or not made.is_file():
            lines = [line for line in (run.stderr + run.stdout).splitlines() if line.strip()]
            said = f": {lines[-1].strip()}" if lines else ""
            how = f"crashed (signal {-run.returncode})" if run.returncode < 0 else "failed"
            raise MeshError(f"{at}TetGen {how} filling this surface with tetrahedra{said}; a self-intersecting "
                            "surface is the usual cause")
        with np.load(made) as out:
            nodes, T = out["nodes"].astype(np.float64), out["T"].astype(np.int64)
    if not np.array_equal(nodes[:len(V)], V) or T.ndim != 2 or T.shape[1] != 4 or len(T) == 0 \
            or T.min() < 0 or T.max() >= len(nodes):
        raise MeshError(f"{at}TetGen changed the surface or returned no tetrahedra")
    edges = nodes[T[:, :3]] - nodes[T[:, 3:]]  # (t, 3, 3)
    flipped = np.linalg.det(edges) < 0
    T[flipped] = T[flipped][:, [1, 0, 2, 3]]
    return nodes, T


def _child(given: str, made: str) -> None:
    """Run TetGen on the arrays in ``given`` and write ``nodes`` and ``T`` to ``made`` (the child process)."""
    import tetgen

    with np.load(given) as surface:
        V, F = surface["V"], surface["F"]
    nodes, T = tetgen.TetGen(V, F.astype(np.int32)).tetrahedralize(switches=SWITCHES)[:2]
    np.savez(made, nodes=nodes, T=T)


if __name__ == "__main__":
    _child(*sys.argv[1:3])
