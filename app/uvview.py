"""UV inspection in the polyscope window, over an :class:`app.uvstate.UVInspection`.

The mesh is drawn on its least-squares plane (``UVInspection.display``) with the shown map as a
checkerboard (``add_parameterization_quantity``, per corner so seams show) or its distortion
(``max(σ1, 1/σ2)`` with :mod:`app.overlays`' colormap and range ``[1, threshold]``); each shown
map's layout is a flat surface mesh to its right, with the same checkerboard or distortion colours.
Flipped triangles are drawn over both views in :data:`FLIP_COLOR` (the shown map's flips on the
mesh, each layout's own on it), the selected triangle in :data:`SELECTED_COLOR` in every view.

A click (press and release within a few pixels, so dragging still turns the camera) picks a
triangle with ``ps.pick``: face ``i`` of any view is face ``i`` of the mesh, so picking in one
view selects the same triangle in all of them.
"""
from __future__ import annotations

import numpy as np
import polyscope as ps
import polyscope.imgui as psim

from njf.operators import bbox_diagonal, face_normals

from .uvstate import GAP, SOURCE_LABELS, STYLES, Layout, UVInspection, distortion_overlay

SURFACE, MARKERS = "uv: mesh", "uv: selected face"
FLIPPED, SELECTED = " (flipped)", " (selected)"
#: Flipped triangles: a blue apart from distortion's reds.
FLIP_COLOR = (0.05, 0.3, 0.95)
SELECTED_COLOR = (1.0, 0.55, 0.05)
_SURFACE_COLOR, _LAYOUT_COLOR = (0.86, 0.82, 0.75), (0.93, 0.93, 0.93)
#: Highlights sit this fraction of the diagonal above their triangles, towards the viewer.
_LIFT = 2e-3
#: Radius of the selected face's marker spheres, as a fraction of the diagonal.
_MARKER = 0.012
#: Checker squares along the diagonal of the map's bounding box.
_CHECKERS = 24


def layout_name(source: str) -> str:
    """The polyscope name of ``source``'s layout."""
    return f"uv: {SOURCE_LABELS[source]} layout"


def lifted_triangles(points: np.ndarray, faces: np.ndarray, lift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Separate copies of triangles ``faces`` (k, 3) of ``points``, moved by ``lift`` (k, 3): (3k, 3) and (k, 3);
    drawn over the triangles they copy (flip highlights, here and in :mod:`app.render`)."""
    P = (points[faces] + lift[:, None, :]).reshape(-1, 3)
    return P, np.arange(len(P)).reshape(-1, 3)


def _register(name: str, points: np.ndarray, faces: np.ndarray, **options):
    """A polyscope surface mesh whose clicks always pick a face: in "auto" mode a click near a corner picked the
    vertex or corner instead, and a fifth of the clicks on a view selected no triangle (measured on a 7-pixel grid)."""
    mesh = ps.register_surface_mesh(name, points, faces, **options)
    mesh.set_selection_mode("faces_only")
    return mesh


class UVView:
    """The polyscope structures of one inspection; every call on the main thread."""

    def __init__(self):
        self._uv: UVInspection | None = None
        self._maps_key = self._selection_key = None
        self._faces: dict[str, np.ndarray] = {}  # highlight structure -> the mesh faces of its triangles
        self._layouts: dict[str, Layout] = {}

    def register(self, uv: UVInspection) -> list[np.ndarray]:
        """Draw a new inspection's mesh (after ``ps.remove_all_structures``); returns the points to frame."""
        self._uv, self._maps_key, self._selection_key, self._faces, self._layouts = uv, None, None, {}, {}
        self._diag = bbox_diagonal(uv.display)
        self._normals = face_normals(uv.display, uv.ops.F)
        _register(SURFACE, uv.display, uv.ops.F, color=_SURFACE_COLOR, smooth_shade=False)
        return self.extent()

    def extent(self) -> list[np.ndarray]:
        """Points spanning the mesh and room for the layouts shown (one if none is computed yet)."""
        uv = self._uv
        width = float(np.ptp(uv.display[:, 0]))
        room = uv.display + np.array([(1.0 + GAP) * width * max(1, len(uv.shown)), 0.0, 0.0])
        return [uv.display, room] + [layout.points for layout in self._layouts.values()]

    def sync(self, uv: UVInspection, threshold: float) -> bool:
        """Bring the structures up to date; ``True`` when a layout appeared (the caller reframes)."""
        maps_key = (uv.style, threshold, tuple((s, id(uv.maps.get(s))) for s in uv.shown))
        grew = False
        if maps_key != self._maps_key:
            before = len(self._layouts)
            self._draw_maps(uv, threshold)
            self._maps_key, grew = maps_key, len(self._layouts) > before
        if (uv.selected, maps_key) != self._selection_key:
            self._draw_selection(uv)
            self._selection_key = (uv.selected, maps_key)
        return grew

    # ------------------------------------------------------------ drawing

    def _draw_maps(self, uv: UVInspection, threshold: float) -> None:
        surface = ps.get_surface_mesh(SURFACE)
        surface.remove_all_quantities()
        main = uv.maps.get(uv.source)
        if main is not None and uv.style == "checker":
            self._checker(surface, main)
        elif main is not None:
            self._distortion(surface, distortion_overlay(main, threshold))
        self._layouts = uv.layouts()
        for source in [s for s in SOURCE_LABELS if s not in self._layouts]:
            if ps.has_surface_mesh(layout_name(source)):
                ps.remove_surface_mesh(layout_name(source))
            self._flips(layout_name(source), None, None, None)
        for source, layout in self._layouts.items():
            # No edges, as on the mesh: at 600 faces they already hid half of the checkerboard (polyscope's
            # Edges checkbox shows them)
            mesh = _register(layout_name(source), layout.points, layout.faces, color=_LAYOUT_COLOR,
                             smooth_shade=False, back_face_policy="identical")
            if uv.style == "distortion":
                self._distortion(mesh, distortion_overlay(uv.maps[source], threshold))
            else:  # the same squares as on the mesh (its face i is the mesh's face i), so the two can be compared
                self._checker(mesh, uv.maps[source])
            lift = np.tile([0.0, 0.0, _LIFT * self._diag], (len(layout.faces), 1))
            self._flips(layout_name(source), layout.points, layout.faces, uv.maps[source].stats.flipped, lift)
        self._flips(SURFACE, uv.display, uv.ops.F, None if main is None else main.stats.flipped,
                    _LIFT * self._diag * self._normals)

    @staticmethod
    def _checker(mesh, shown) -> None:
        """A checkerboard of the map ``shown`` (per corner, so seams show) on ``mesh``, whose faces are the map's."""
        corners = shown.uv.corners.reshape(-1, 2)
        size = float(np.linalg.norm(np.ptp(corners, axis=0))) / _CHECKERS  # in the map's own units
        mesh.add_parameterization_quantity("uv", corners, defined_on="corners", coords_type="unit",
                                           viz_style="checker", checker_size=size, enabled=True)

    @staticmethod
    def _distortion(mesh, overlay) -> None:
        mesh.add_scalar_quantity(overlay.name, overlay.values, defined_on=overlay.defined_on,
                                 vminmax=overlay.vminmax, cmap=overlay.cmap, enabled=True)

    def _flips(self, name: str, points, faces, flipped, lift=None) -> None:
        """Draw ``flipped`` (m,) faces of a view over it, or remove the drawing (none flipped, or ``None``)."""
        name += FLIPPED
        which = np.zeros(0, np.int64) if flipped is None else np.flatnonzero(flipped)
        if len(which) == 0:
            if ps.has_surface_mesh(name):
                ps.remove_surface_mesh(name)
            self._faces.pop(name, None)
            return
        P, T = lifted_triangles(points, faces[which], lift[which])
        # a flipped triangle of a layout faces away from the viewer: light both sides alike
        _register(name, P, T, color=FLIP_COLOR, smooth_shade=False, back_face_policy="identical")
        self._faces[name] = which

    def _draw_selection(self, uv: UVInspection) -> None:
        highlight = uv.highlight()
        if highlight is None:
            if ps.has_point_cloud(MARKERS):
                ps.remove_point_cloud(MARKERS)
        else:  # one triangle is hard to spot on a large mesh: a sphere on it in every view
            centroids = [highlight.surface.mean(axis=0)] + [c.mean(axis=0) for c in highlight.layouts.values()]
            cloud = ps.register_point_cloud(MARKERS, np.array(centroids), color=SELECTED_COLOR)
            cloud.set_radius(_MARKER * self._diag, relative=False)
        views = {SURFACE: None if highlight is None else highlight.surface}
        for source in SOURCE_LABELS:
            views[layout_name(source)] = None if highlight is None else highlight.layouts.get(source)
        for view, corners in views.items():
            name = view + SELECTED
            if corners is None:
                if ps.has_surface_mesh(name):
                    ps.remove_surface_mesh(name)
                self._faces.pop(name, None)
                continue
            up = self._normals[highlight.face] if view == SURFACE else np.array([0.0, 0.0, 1.0])
            P = corners + 2.0 * _LIFT * self._diag * up  # above the flip highlight
            _register(name, P, np.array([[0, 1, 2]]), color=SELECTED_COLOR, smooth_shade=False,
                      edge_width=2.0, edge_color=(0.2, 0.1, 0.0))
            self._faces[name] = np.array([highlight.face])

    # ------------------------------------------------------------ picking

    def pick(self, x: float, y: float) -> int | None:
        """The mesh face under the pixel ``(x, y)`` in any view (``None``: nothing of this inspection)."""
        result = ps.pick(screen_coords=(x, y))
        if not result.is_hit or result.structure_data.get("element_type") != "face":
            return None
        name, k = result.structure_name, int(result.structure_data["index"])
        if name in self._faces:
            return int(self._faces[name][k])
        if name == SURFACE or name in {layout_name(s) for s in self._layouts}:
            return k
        return None

    # ------------------------------------------------------------ panel

    def section(self, state) -> None:
        """The panel's UV section: map source, comparison, colouring, statistics, the selected face."""
        uv = state.uv
        if not psim.CollapsingHeader("UV maps", psim.ImGuiTreeNodeFlags_DefaultOpen):
            return
        psim.Text("show")
        for s in uv.sources:
            psim.SameLine()
            if psim.RadioButton(f"{SOURCE_LABELS[s]}##source", uv.source == s):
                uv.set_source(s)
        others = [s for s in uv.sources if s != uv.source]
        if psim.BeginCombo("compare with", SOURCE_LABELS.get(uv.compare, "nothing")):
            for s in [None, *others]:
                if psim.Selectable(SOURCE_LABELS.get(s, "nothing"), uv.compare == s):
                    uv.set_compare(s)
            psim.EndCombo()
        psim.Text("colour")
        for style in STYLES:
            psim.SameLine()
            if psim.RadioButton(style, uv.style == style):
                uv.set_style(style)
        changed, t = psim.SliderFloat("threshold##uv", state.threshold, 2.0, 50.0, "%.1f")
        if changed:
            state.set_threshold(t)
        for s in uv.shown:
            shown = uv.maps.get(s)
            line = shown.summary(state.threshold) if shown else uv.errors.get(s, "computing...")
            psim.TextWrapped(f"{SOURCE_LABELS[s]}: {line}")
        psim.TextColored((0.45, 0.65, 1.0, 1.0), "flipped triangles in blue")  # FLIP_COLOR, readable on the panel
        highlight = uv.highlight()
        if highlight is None:
            psim.TextWrapped("click a triangle in either view to select it in both")
            return
        parts = [f"{SOURCE_LABELS[s]} {d:.3g}{' (flipped)' if highlight.flipped[s] else ''}"
                 for s, d in highlight.distortion.items()]
        psim.TextWrapped(f"face {highlight.face}: distortion {', '.join(parts) or '-'}")
        if psim.Button("clear selection"):
            uv.select_face(None)
