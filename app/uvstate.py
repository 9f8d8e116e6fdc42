"""UV inspection's state in plain Python: which maps are shown, their statistics, the selected face.

A UV scene (:func:`app.scene.open_scene` with ``uv=``, or a UV model) shows one disk-like
mesh and its UV maps from up to four sources (:data:`UV_SOURCES`): the file's texture
coordinates, SLIM and LSCM (:func:`njf.uvmap.reference_uv`), and a UV model's prediction
(``njf.uvmodel.UVPredictor``). :class:`UVInspection` holds

* the map shown (:attr:`~UVInspection.source`) and an optional second one drawn beside it
  for comparison (:attr:`~UVInspection.compare`), computed on demand (:meth:`~UVInspection.wanted`,
  :meth:`~UVInspection.compute`) and kept per source;
* per map, :class:`njf.uvmap.UVStats` (flips, distortion ``max(σ1, 1/σ2)``); maps of
  arbitrary scale (the file's, LSCM's) are measured at the surface's area (:func:`njf.uvmap.equal_area`);
* what is drawn: the mesh moved rigidly onto its least-squares plane facing ``+z``
  (:func:`njf.uvdata.align_to_plane`), and each map's flat layout, scaled to the surface's
  area, turned onto the mesh's projection (:func:`njf.uvdata.procrustes_2d`) and placed to its
  right (:meth:`~UVInspection.layouts`); face ``i`` of every layout is face ``i`` of the mesh;
* the selected face and its triangle in every view (:meth:`~UVInspection.highlight`), so a click
  in either view highlights the same triangle in the other.

libigl holds the GIL during SLIM and LSCM (one SLIM iteration on the 22,704-triangle camel head
took 0.3-0.4 s), so on meshes above :data:`CHILD_FACES` triangles a threaded inspection computes
them in a child process; nothing here imports polyscope.
"""
from __future__ import annotations

import multiprocessing
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from njf.errors import NJFError
from njf.preprocess import PreparedMesh
from njf.uvdata import align_to_plane, procrustes_2d
from njf.uvmap import UVMap, UVStats, equal_area, reference_uv, uv_stats

from . import overlays

#: Where a UV map comes from, in the order the panel lists them.
UV_SOURCES = ("file", "slim", "lscm", "model")
#: What the panel calls them.
SOURCE_LABELS = {"file": "file (vt)", "slim": "SLIM", "lscm": "LSCM", "model": "model"}
#: Sources whose scale means nothing (a texture atlas, LSCM's two pins): measured at the surface's area.
ARBITRARY_SCALE = ("file", "lscm")
#: How the faces are coloured: the map's checkerboard, or distortion as :mod:`app.overlays` colours it.
STYLES = ("checker", "distortion")
#: A threaded inspection runs SLIM and LSCM in a child process on meshes with more triangles than this.
CHILD_FACES = 5000
#: Space between the mesh and a layout, and between two layouts, in widths of the mesh.
GAP = 0.15


@dataclass(frozen=True, eq=False)
class UVInputs:
    """What a UV scene brings besides its mesh.

    Attributes
    ----------
    file : UVMap or None
        The mesh file's texture coordinates (:func:`njf.uvmap.read_uv`).
    model : object or None
        A UV model on this mesh (``njf.uvmodel.UVPredictor``: ``predict() -> (n, 2)``).
    initial : str
        The source shown first.
    """

    file: UVMap | None = None
    model: Any = None
    initial: str = "slim"


@dataclass(frozen=True, eq=False)
class Layout:
    """A UV map drawn flat: ``points`` (k, 3) with ``z = 0`` and ``faces`` (m, 3), face ``i`` the mesh's face ``i``."""

    points: np.ndarray
    faces: np.ndarray


@dataclass(frozen=True, eq=False)
class ShownMap:
    """One computed UV map.

    Attributes
    ----------
    source : str
    uv : UVMap
        As measured (maps of :data:`ARBITRARY_SCALE` at the surface's area).
    stats : UVStats
    flat : Layout
        Its layout at the mesh's area over the mesh's projection, before placement beside it.
    seconds : float
        Time to compute it.
    """

    source: str
    uv: UVMap
    stats: UVStats
    flat: Layout
    seconds: float

    def summary(self, threshold: float) -> str:
        """One line: flips and distortion."""
        d = self.stats.distortion
        return (f"{self.stats.flips} flipped, {self.stats.above(threshold)} above {threshold:g}, "
                f"max distortion {d.max():.3g}")


@dataclass(frozen=True, eq=False)
class Highlight:
    """The selected face in every view.

    Attributes
    ----------
    face : int
    surface : (3, 3) float64
        Its corners on the drawn mesh.
    layouts : dict of str to (3, 3) float64
        Its corners in each placed layout, by source.
    flipped : dict of str to bool
    distortion : dict of str to float
    """

    face: int
    surface: np.ndarray
    layouts: dict
    flipped: dict
    distortion: dict


def distortion_overlay(shown: ShownMap, threshold: float) -> overlays.Overlay:
    """A map's distortion as :func:`app.overlays.distortion` draws a prediction's (same colormap and range)."""
    d = np.nan_to_num(shown.stats.distortion, posinf=np.finfo(np.float64).max)  # a collapsed triangle is inf
    return overlays.Overlay("distortion", d, "faces", (1.0, float(threshold)), overlays.CMAP, shown.summary(threshold))


class _ChildMaps:
    """SLIM and LSCM in a child process (spawned on first use), cancellable between polls."""

    def __init__(self):
        self._pool = None

    def reference(self, V, F, method: str, name: str, cancelled: Callable[[], bool]) -> np.ndarray | None:
        if self._pool is None:
            self._pool = multiprocessing.get_context("spawn").Pool(1)
        result = self._pool.apply_async(reference_uv, (V, F, method, name))
        while not result.ready():
            if cancelled():
                self.close()  # the child may be deep in SLIM: stop it
                return None
            result.wait(0.05)
        return result.get()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool = None


class UVInspection:
    """The UV maps of one mesh and what the user looks at.

    Parameters
    ----------
    mesh : PreparedMesh
    inputs : UVInputs
    name : str
        The mesh's name in messages.
    threaded : bool
        SLIM and LSCM of large meshes in a child process (see :data:`CHILD_FACES`).

    Attributes
    ----------
    sources : tuple of str
        The sources this mesh has (``file`` and ``model`` only when given).
    source : str
        The map shown.
    compare : str or None
        A second map drawn beside the first.
    style : str
        One of :data:`STYLES`.
    selected : int or None
        The selected face.
    maps : dict of str to ShownMap
        Computed maps.
    errors : dict of str to str
        Why a source has no map (one line).
    display : (n, 3) float64
        The mesh as drawn: on its least-squares plane, normal ``+z``.
    """

    def __init__(self, mesh: PreparedMesh, inputs: UVInputs, name: str = "mesh", threaded: bool = False):
        self.ops, self.inputs, self.name = mesh.ops, inputs, name
        self.sources = tuple(s for s in UV_SOURCES if (s != "file" or inputs.file is not None)
                             and (s != "model" or inputs.model is not None))
        if inputs.initial not in self.sources:
            raise NJFError(f"{name}: no {SOURCE_LABELS.get(inputs.initial, inputs.initial)} UV map to show")
        self.source, self.compare = inputs.initial, None
        self.style = STYLES[0]
        self.selected: int | None = None
        self.maps: dict[str, ShownMap] = {}
        self.errors: dict[str, str] = {}
        self.display = align_to_plane(self.ops.V, self.ops.F)[0]
        self._child = _ChildMaps() if threaded and self.ops.n_faces > CHILD_FACES else None

    # ------------------------------------------------------------ choices

    def _check(self, source: str) -> str:
        if source not in self.sources:
            raise ValueError(f"unknown UV source {source!r}; this mesh has {', '.join(self.sources)}")
        return source

    def set_source(self, source: str) -> None:
        """Show ``source``'s map (computed on demand)."""
        self.source = self._check(source)
        if self.compare == source:
            self.compare = None

    def set_compare(self, source: str | None) -> None:
        """Draw ``source``'s map beside the shown one (``None``: no comparison)."""
        self.compare = None if source is None or source == self.source else self._check(source)

    def set_style(self, style: str) -> None:
        """Colour faces by the map's checkerboard or by distortion."""
        if style not in STYLES:
            raise ValueError(f"unknown style {style!r}; valid styles are {', '.join(STYLES)}")
        self.style = style

    def select_face(self, face: int | None) -> None:
        """Select face ``face`` (``None``: nothing)."""
        if face is not None and not 0 <= face < self.ops.n_faces:
            raise IndexError(f"no face {face}; the mesh has {self.ops.n_faces}")
        self.selected = None if face is None else int(face)

    @property
    def shown(self) -> list[str]:
        """The sources drawn, left to right."""
        return [s for s in (self.source, self.compare) if s is not None]

    # ------------------------------------------------------------ computing

    def wanted(self) -> list[str]:
        """Shown sources with neither a map nor an error yet."""
        return [s for s in self.shown if s not in self.maps and s not in self.errors]

    def compute(self, source: str, cancelled: Callable[[], bool] = lambda: False) -> ShownMap | None:
        """Compute ``source``'s map and its statistics (slow: the worker thread calls it); ``None`` if cancelled.

        Raises
        ------
        NJFError
            The map cannot be made (not a disk for SLIM/LSCM, a failing model).
        """
        t = time.perf_counter()
        ops = self.ops
        if source == "file":
            uv = self.inputs.file
        elif source == "model":
            uv = UVMap.from_vertices(ops.F, self.inputs.model.predict())
        elif self._child is not None:
            UV = self._child.reference(ops.V, ops.F, source, self.name, cancelled)
            if UV is None:
                return None
            uv = UVMap.from_vertices(ops.F, UV)
        else:
            uv = UVMap.from_vertices(ops.F, reference_uv(ops.V, ops.F, source, self.name))
        if not np.isfinite(uv.corners).all():
            raise NJFError(f"{self.name}: the {SOURCE_LABELS[source]} UV map is not finite")
        if source in ARBITRARY_SCALE:
            uv = equal_area(ops, uv, f"{self.name}: the {SOURCE_LABELS[source]} UV map")
        stats = uv_stats(ops, uv)
        return ShownMap(source, uv, stats, self._flat(uv, stats), time.perf_counter() - t)

    def _flat(self, uv: UVMap, stats: UVStats) -> Layout:
        """``uv`` at the mesh's area, turned (no reflection) onto the drawn mesh's projection."""
        F = self.ops.F
        if uv.vertices is not None:
            P, faces, target = uv.vertices, F, self.display[:, :2]
        else:  # seams: one point per corner
            P, faces, target = uv.corners.reshape(-1, 2), np.arange(3 * len(F)).reshape(-1, 3), \
                self.display[F].reshape(-1, 3)[:, :2]
        uv_area = float(self.ops.areas @ np.abs(np.linalg.det(stats.jacobians)))
        P = procrustes_2d(target, P * np.sqrt(self.ops.areas.sum() / max(uv_area, 1e-300)))
        return Layout(np.concatenate([P, np.zeros((len(P), 1))], axis=1), faces)

    def take(self, results: dict) -> None:
        """Store what :meth:`compute` gave: ``source -> ShownMap`` or ``source -> error line``."""
        for source, value in results.items():
            if isinstance(value, ShownMap):
                self.maps[source] = value
            else:
                self.errors[source] = value

    def close(self) -> None:
        """Stop the child process, if any."""
        if self._child is not None:
            self._child.close()

    # ------------------------------------------------------------ drawing

    def layouts(self) -> dict[str, Layout]:
        """The shown maps' layouts placed left to right beside the drawn mesh (computed ones only)."""
        width = float(np.ptp(self.display[:, 0])) or 1.0
        right, out = float(self.display[:, 0].max()), {}
        for source in self.shown:
            if source not in self.maps:
                continue
            flat = self.maps[source].flat
            shift = right + GAP * width - float(flat.points[:, 0].min())
            points = flat.points + np.array([shift, 0.0, 0.0])
            out[source] = Layout(points, flat.faces)
            right = float(points[:, 0].max())
        return out

    def highlight(self) -> Highlight | None:
        """The selected face's triangle in the mesh and in every placed layout, with its flip and distortion."""
        i = self.selected
        if i is None:
            return None
        placed = self.layouts()
        return Highlight(i, self.display[self.ops.F[i]],
                         {s: layout.points[layout.faces[i]] for s, layout in placed.items()},
                         {s: bool(self.maps[s].stats.flipped[i]) for s in placed},
                         {s: float(self.maps[s].stats.distortion[i]) for s in placed})
