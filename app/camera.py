"""Screen-space picking and dragging of handles, and framing a mesh, as plain camera math (no polyscope import).

:class:`Camera` is a snapshot of polyscope's view, perspective or orthographic: the 4x4
world-to-view matrix (``ps.get_camera_view_matrix()``, the camera looking down its ``-z``),
the vertical field of view (or, orthographic, the view's height in world units) and the
window size in pixels, with ``(0, 0)`` the top-left corner as in ImGui's mouse position.
:func:`pick` finds what is under the mouse on screen (a sphere within a few pixels of its
outline, the one nearest to the camera first); :class:`Drag` moves a grabbed handle in the
plane through it facing the camera, or, with the depth modifier, towards or away from the
camera. :func:`label_anchors` says where the spheres' names go on screen
(:func:`spread_labels` keeps them apart), and :func:`fit_view` (:func:`fit_ortho_view` for an
orthographic view) places the camera so that a point set fills the part of the window that
the panels leave free.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Camera:
    """A perspective or an orthographic camera.

    Attributes
    ----------
    view : (4, 4) float64
        World to view coordinates.
    fov_deg : float
        Vertical field of view in degrees (perspective).
    width, height : int
        Window size in pixels.
    ortho_half_height : float or None
        ``None``: a perspective camera. Otherwise an orthographic one, whose window spans
        ``2 * ortho_half_height`` world units from bottom to top (polyscope's orthographic
        projection: ``2 * length_scale * tan(fov / 2)``, see :func:`ortho_half_height`).
    """

    view: np.ndarray
    fov_deg: float
    width: int
    height: int
    ortho_half_height: float | None = None

    @property
    def position(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        R, t = self.view[:3, :3], self.view[:3, 3]
        return -R.T @ t

    @property
    def look(self) -> np.ndarray:
        """Unit viewing direction in world coordinates."""
        return -self.view[2, :3] / np.linalg.norm(self.view[2, :3])

    @property
    def orthographic(self) -> bool:
        """Whether this is an orthographic camera."""
        return self.ortho_half_height is not None

    @property
    def _focal(self) -> float:
        """Pixels per unit of ``x / depth`` (and ``y / depth``); orthographic: per world unit of ``x`` (and ``y``)."""
        if self.orthographic:
            return 0.5 * self.height / self.ortho_half_height
        return 0.5 * self.height / np.tan(np.radians(self.fov_deg) / 2.0)

    def _offset(self, x: float, y: float) -> np.ndarray:
        """Pixel ``(x, y)`` in view coordinates ``(3,)`` on the plane one unit in front (perspective) or on the
        camera's own plane (orthographic)."""
        return np.array([(x - 0.5 * self.width) / self._focal, -(y - 0.5 * self.height) / self._focal,
                         0.0 if self.orthographic else -1.0])

    def project(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel positions ``(k, 2)`` and depths ``(k,)`` (positive in front) of world points ``P`` ``(k, 3)``."""
        P = np.atleast_2d(np.asarray(P, dtype=np.float64))
        C = P @ self.view[:3, :3].T + self.view[:3, 3]
        depth = -C[:, 2]
        scale = 1.0 if self.orthographic else depth
        with np.errstate(divide="ignore", invalid="ignore"):
            px = np.stack([0.5 * self.width + self._focal * C[:, 0] / scale,
                           0.5 * self.height - self._focal * C[:, 1] / scale], axis=1)
        return px, depth

    def origin(self, x: float, y: float) -> np.ndarray:
        """Where the ray through pixel ``(x, y)`` starts ``(3,)``: the camera centre, or (orthographic) the pixel's
        point on the camera's plane."""
        if self.orthographic:
            return self.position + self.view[:3, :3].T @ self._offset(x, y)
        return self.position

    def ray(self, x: float, y: float) -> np.ndarray:
        """Unit world direction of the ray through pixel ``(x, y)`` (orthographic: the viewing direction)."""
        if self.orthographic:
            return self.look
        d = self.view[:3, :3].T @ self._offset(x, y)
        return d / np.linalg.norm(d)

    def pixel_size(self, depth):
        """World length of one pixel at ``depth`` (float or array) in front of the camera (orthographic: the
        same at every depth)."""
        if self.orthographic:
            return np.full(np.shape(depth), 1.0 / self._focal)[()]
        return depth / self._focal

    def on_plane(self, x: float, y: float, point: np.ndarray, normal: np.ndarray) -> np.ndarray | None:
        """Where the ray through ``(x, y)`` meets the plane through ``point`` with ``normal`` (None: none in front)."""
        d, o = self.ray(x, y), self.origin(x, y)
        denom = float(d @ normal)
        if abs(denom) < 1e-9:
            return None
        s = float((np.asarray(point) - o) @ normal) / denom
        return o + s * d if s > 0 else None


def ortho_half_height(length_scale: float, fov_deg: float) -> float:
    """Half the world height that polyscope's orthographic view spans, ``2 * length_scale * tan(fov / 2)``: its
    projection is ``glm::ortho`` of that half height (``view.cpp``, ``getCameraPerspectiveMatrix``), and zooming an
    orthographic view changes its field of view, not the camera's position."""
    return 2.0 * float(length_scale) * float(np.tan(np.radians(fov_deg) / 2.0))


def pick(camera: Camera, points: np.ndarray, radius: float, x: float, y: float, slack_px: float,
         owners: np.ndarray | None = None) -> int | None:
    """What is under pixel ``(x, y)``: a sphere's outline within ``slack_px`` pixels; nearest to the camera wins.

    Parameters
    ----------
    camera : Camera
    points : (k, 3) float
        Sphere centres (``radius`` 0: points).
    radius : float
        Sphere radius (world units).
    x, y : float
        Mouse position in pixels.
    slack_px : float
    owners : (k,) int, optional
        What each point stands for (default: its index).

    Returns
    -------
    int or None
        The owner of the point hit.
    """
    if len(points) == 0:
        return None
    px, depth = camera.project(points)
    with np.errstate(invalid="ignore", divide="ignore"):
        reach = radius / camera.pixel_size(depth) + slack_px
    hit = (depth > 0) & (np.linalg.norm(px - [x, y], axis=1) <= reach)
    if not hit.any():
        return None
    k = int(np.flatnonzero(hit)[np.argmin(depth[hit])])
    return k if owners is None else int(owners[k])


def label_anchors(camera: Camera, points: np.ndarray, radius: float, gap_px: float = 4.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Where the names of spheres go on screen: ``gap_px`` right of each sphere's outline, at its centre's height.

    Parameters
    ----------
    camera : Camera
    points : (k, 3) float
        Sphere centres.
    radius : float
        Sphere radius (world units).
    gap_px : float

    Returns
    -------
    anchors : (k, 2) float
        The left end of each name's line, vertically centred on it (pixels).
    shown : (k,) bool
        In front of the camera with its anchor inside the window (a sphere behind the camera projects
        mirrored: its name would stand where it is not).
    """
    px, depth = camera.project(points)
    with np.errstate(invalid="ignore", divide="ignore"):
        anchors = px + np.stack([radius / camera.pixel_size(depth) + gap_px, np.zeros(len(px))], axis=1)
        shown = (depth > 0) & np.isfinite(anchors).all(axis=1) & (anchors >= 0).all(axis=1) \
            & (anchors[:, 0] < camera.width) & (anchors[:, 1] < camera.height)
    return anchors, shown


def spread_labels(corners: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Top-left corners ``(k, 2)`` of text boxes ``sizes`` ``(k, 2)`` (pixels), moved down until none overlaps another.

    Boxes are placed from the top of the screen down; one that overlaps a placed box moves just below it (the
    names of a zoomed-out critter's feet were drawn over each other). A box that overlaps nothing stays.
    """
    placed = np.array(corners, dtype=np.float64)
    order = np.lexsort((placed[:, 0], placed[:, 1]))
    for n, i in enumerate(order):
        moved = True
        while moved:
            moved = False
            for j in order[:n]:
                if (placed[j, 0] - sizes[i, 0] < placed[i, 0] < placed[j, 0] + sizes[j, 0]
                        and placed[j, 1] - sizes[i, 1] < placed[i, 1] < placed[j, 1] + sizes[j, 1]):
                    placed[i, 1] = placed[j, 1] + sizes[j, 1]
                    moved = True
    return placed


class Drag:
    """One drag gesture of a handle: mouse positions -> target positions.

    Parameters
    ----------
    camera : Camera
        The view when the drag started (camera motion is suspended while dragging).
    target : (3,) float
        The handle's target when grabbed.
    x, y : float
        Where the mouse grabbed it.
    depth_mode : bool
        Start in depth mode (see :meth:`move`).
    """

    def __init__(self, camera: Camera, target: np.ndarray, x: float, y: float, depth_mode: bool = False):
        self.camera, self.normal = camera, camera.look
        self.last = np.asarray(target, dtype=np.float64).copy()
        self._anchor(x, y, depth_mode)

    def _anchor(self, x: float, y: float, depth_mode: bool) -> None:
        """Restart the motion from the current target at ``(x, y)`` (no jump when the mode changes)."""
        self.depth_mode, self.anchor, self.anchor_y = depth_mode, self.last.copy(), float(y)
        self.depth = float((self.anchor - self.camera.position) @ self.normal)
        hit = self.camera.on_plane(x, y, self.anchor, self.normal)
        self.offset = np.zeros(3) if hit is None else self.anchor - hit  # the grabbed point stays under the mouse

    def move(self, x: float, y: float, depth_mode: bool = False) -> np.ndarray:
        """The target for the mouse at ``(x, y)``.

        Without ``depth_mode`` the handle follows the mouse in the plane through it facing the
        camera; with it, moving the mouse up pushes the handle away from the camera, one pixel's
        width (at the handle's depth) per pixel, and sideways motion is ignored.
        """
        if depth_mode != self.depth_mode:
            self._anchor(x, y, depth_mode)
        if depth_mode:
            self.last = self.anchor + (self.anchor_y - y) * self.camera.pixel_size(self.depth) * self.normal
        else:
            hit = self.camera.on_plane(x, y, self.anchor, self.normal)
            if hit is not None:
                self.last = hit + self.offset
        return self.last.copy()


#: The narrowest band between the panels that a view is fitted into (narrower: the whole window). It was 30% of
#: the width, which at 900x600 (a 190-pixel band) put the critter's head under the NJF panel.
MIN_BAND_PX = 150


def box_corners(low, high) -> np.ndarray:
    """The eight corners ``(8, 3)`` of the box ``[low, high]``."""
    return np.array(np.meshgrid(*zip(low, high))).reshape(3, -1).T


def camera_basis(direction, up=(0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The right and up unit vectors ``(3,)`` of a camera looking along ``-direction`` (a unit vector, not
    along ``up``) that keeps ``up`` up."""
    right = np.cross(-np.asarray(direction, dtype=np.float64), up)
    right /= np.linalg.norm(right)
    return right, np.cross(right, -np.asarray(direction, dtype=np.float64))


def _in_view(points: np.ndarray, direction, up) -> tuple:
    """``(d, right, up, center, Q, (x, y, w))``: the unit ``direction``, the camera's right and up vectors (3,),
    the centre of the points' bounding box, the points from it ``(k, 3)``, and their coordinates ``(k,)`` along
    right, up and ``d``."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    right, cam_up = camera_basis(d, up)
    center = (P.min(axis=0) + P.max(axis=0)) / 2.0
    Q = P - center
    return d, right, cam_up, center, Q, (Q @ right, Q @ cam_up, Q @ d)


def _band(width: float, height: float, left_px: float, right_px: float, margin: float) -> tuple[float, ...]:
    """The free band's pixel bounds ``x_lo, x_hi, y_lo, y_hi`` relative to the window's centre (x to the right,
    y up), and the window's height (at least one pixel: a minimized window reports 0 x 0)."""
    width, height = max(float(width), 1.0), max(float(height), 1.0)
    if width - left_px - right_px < MIN_BAND_PX:
        left_px = right_px = 0.0
    band_w = width - left_px - right_px
    return (left_px - width / 2.0 + margin * band_w, width / 2.0 - right_px - margin * band_w,
            -(0.5 - margin) * height, (0.5 - margin) * height, height)


def fit_ortho_view(points: np.ndarray, direction, width: int, height: int, left_px: float = 0.0,
                   right_px: float = 0.0, margin: float = 0.06, up=(0.0, 1.0, 0.0)
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`fit_view` for an orthographic camera: the same band, filled by the zoom (the view's world height)
    instead of the camera's distance.

    Returns
    -------
    eye, target : (3,) float64
        For ``look_at(eye, target)``; the eye stands in front of every point (by the points' extent).
    half_height : float
        Half the world height the window must span (:attr:`Camera.ortho_half_height`).
    """
    d, right, cam_up, center, _, (x, y, w) = _in_view(points, direction, up)
    x_lo, x_hi, y_lo, y_hi, height = _band(width, height, left_px, right_px, margin)
    spans = np.array([np.ptp(x), np.ptp(y)])
    extent = max(float(spans.max()), 1e-12)
    # Pixels per world unit: the tighter axis decides (an axis along which the points are flat takes the other's).
    scale = float(np.min(np.array([x_hi - x_lo, y_hi - y_lo]) / np.maximum(spans, 1e-12 * extent)))
    # The box's centre goes to the band's centre: px = scale (coordinate - shift), so shift = mid - band mid / scale.
    sx = (x.max() + x.min()) / 2.0 - (x_lo + x_hi) / 2.0 / scale
    sy = (y.max() + y.min()) / 2.0 - (y_lo + y_hi) / 2.0 / scale
    target = center + sx * right + sy * cam_up
    reach = max(float(w.max()), 0.0) + max(extent, float(np.ptp(w)))
    return target + reach * d, target, 0.5 * height / scale


def ortho_fov(length_scale: float, half_height: float) -> float:
    """The field of view (degrees) at which polyscope's orthographic view spans ``half_height``: the inverse of
    :func:`ortho_half_height`."""
    return float(np.degrees(2.0 * np.arctan(half_height / (2.0 * float(length_scale)))))


def fit_view(points: np.ndarray, direction, fov_deg: float, width: int, height: int, left_px: float = 0.0,
             right_px: float = 0.0, margin: float = 0.06, up=(0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A camera looking along ``-direction`` that shows every point inside the window's free band.

    The free band is the window less ``left_px`` and ``right_px`` pixels at its sides (the panels),
    shrunk by ``margin`` of its size on every side. The camera is shifted sideways (and up or down)
    so that the points' projection is centred in the band, and placed as close as perspective
    allows, found by bisection on the exact projection of every point (a bounding-box fit
    centred on the window put the critter's nose under the right panel).

    Parameters
    ----------
    points : (k, 3) float
    direction : (3,) float
        From the points towards the camera (normalized here).
    fov_deg : float
        Vertical field of view.
    width, height : int
        Window size in pixels.
    left_px, right_px : float
        Pixels covered at the left and right edges; ignored if they leave a band narrower than
        :data:`MIN_BAND_PX`.
    margin : float
        Share of the band's width and height kept empty on each side.
    up : (3,) float
        The camera's up direction.

    Returns
    -------
    eye, target : (3,) float64
        For ``look_at(eye, target)``; ``target`` projects to the window's centre.
    """
    d, right, cam_up, center, Q, (x, y, w) = _in_view(points, direction, up)
    x_lo, x_hi, y_lo, y_hi, height = _band(width, height, left_px, right_px, margin)
    focal = 0.5 * height / np.tan(np.radians(fov_deg) / 2.0)

    # At distance D a point's depth is D - w, and the shifts that keep it in the band are bounded by
    # x - x_hi (D - w) / focal = (x + x_hi w / focal) - x_hi D / focal (and alike): extremes over the points of
    # values that do not depend on D, taken once here, so the bisection below costs nothing per step (it
    # took 189 ms at 400K triangles when every step projected every point).
    w_max = float(w.max())
    bounds = [(x_hi, (x + x_hi / focal * w).max()), (x_lo, (x + x_lo / focal * w).min()),
              (y_hi, (y + y_hi / focal * w).max()), (y_lo, (y + y_lo / focal * w).min())]

    def shifts(D: float):
        """The camera's sideways and vertical shift at distance ``D``, or None if no shift shows every point."""
        if D <= w_max:
            return None
        sx_lo, sx_hi, sy_lo, sy_hi = (float(extreme) - edge * D / focal for edge, extreme in bounds)
        if sx_lo > sx_hi or sy_lo > sy_hi:
            return None
        return (sx_lo + sx_hi) / 2.0, (sy_lo + sy_hi) / 2.0

    extent = max(float(np.abs(Q).max()), 1e-12)
    near, far = w_max, w_max + extent
    for _ in range(64):  # the band is never empty, so some distance fits: 2**64 extents is far past it
        if shifts(far) is not None:
            break
        near, far = far, far + 2.0 * (far - w_max)
    for _ in range(50):
        mid = (near + far) / 2.0
        near, far = (near, mid) if shifts(mid) is not None else (mid, far)
    sx, sy = shifts(far) or (0.0, 0.0)
    target = center + sx * right + sy * cam_up
    return target + far * d, target
