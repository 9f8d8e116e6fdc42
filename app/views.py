"""Named camera views: capture and restore polyscope's camera, and fixed scene extents.

A :class:`View` is either polyscope's own view JSON (what :func:`capture` records:
the view matrix, projection, clip planes, up and front directions) or a hand-written
camera position and target. Either way it carries the vertical field of view, which
polyscope 2.6.1's ``set_view_from_json`` ignores: :func:`restore` sets it explicitly.
An orthographic view carries the world height its image spans (``ortho_height``):
polyscope's orthographic zoom is its field of view relative to the scene's length scale,
which differs between the viewer's scene and a figure's, so the field of view alone would
render another zoom. :func:`restore` sets the projection of every view, so an
orthographic one does not leave the next view orthographic.
The window size stored in polyscope's JSON is left out, so restoring a view never
resizes the window (the renderer sets its own resolution).

polyscope places the clip planes and the ground plane from the scene extents (bounding
box and length scale), which it recomputes from whatever is registered: a deformed
mesh moves them. :func:`fix_extents` pins them, so one view frames every method of a
figure identically.

:func:`request` / :func:`take_request` hand a view to the window's next frame: the
viewer frames each newly registered scene itself, so a preset's view is restored
after that, from the panel (polyscope has one window per process, hence one request slot).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace

import numpy as np
import polyscope as ps

from njf.errors import OptionsError
from njf.options import FLOAT32_MAX, check_keys, finite_number, finite_numbers, shown

from .camera import Camera, box_corners, fit_view, ortho_fov, ortho_half_height

#: Polyscope view-JSON keys that are not part of a view (restoring them would resize the window).
_WINDOW_KEYS = ("windowWidth", "windowHeight")
#: polyscope's camera is float32: larger coordinates would become infinite there.
_LIMIT = FLOAT32_MAX
_VIEW_KEYS = ("polyscope", "eye", "target", "direction", "fov", "ortho_height")
#: The names in polyscope's view JSON (polyscope 2.x, ``ps.get_view_as_json``).
_POLYSCOPE_NAMES = ("frontDir", "navigateStyle", "projectionMode", "upDir", "viewRelativeMode")
#: What polyscope's view JSON names its projections (anything else it reads as perspective, without a word).
_PROJECTION_MODES = ("Perspective", "Orthographic")
_POLYSCOPE_KEYS = ("farClip", "fov", "nearClip", "viewCenter", "viewMat", *_POLYSCOPE_NAMES, *_WINDOW_KEYS)
DEFAULT_FOV = 45.0
#: From the scene's centre towards the camera, for views framed automatically.
DEFAULT_DIRECTION = (0.35, 0.3, 1.0)


@dataclass(frozen=True)
class View:
    """One camera: polyscope's view JSON, an eye and a target, or a direction to frame the scene from.

    Attributes
    ----------
    fov : float
        Vertical field of view in degrees.
    polyscope : dict or None
        Polyscope's view JSON (``ps.get_view_as_json``) without the window size.
    eye, target : (3,) tuple of float or None
        Camera position and the point it looks at.
    direction : (3,) tuple of float or None
        From the scene's centre towards the camera; :meth:`resolved` fits the scene box into the image.
    ortho_height : float or None
        An orthographic view: the world height the image spans from bottom to top (``fov`` is then
        unused). ``None``: perspective, unless polyscope's JSON says orthographic (a view saved before
        this field: restored at its field of view, relative to the scene's length scale).
    """

    fov: float = DEFAULT_FOV
    polyscope: dict | None = None
    eye: tuple[float, float, float] | None = None
    target: tuple[float, float, float] | None = None
    direction: tuple[float, float, float] | None = None
    ortho_height: float | None = None

    def __post_init__(self):
        kinds = [self.polyscope is not None, self.eye is not None and self.target is not None,
                 self.direction is not None]
        if sum(kinds) != 1 or (self.eye is None) != (self.target is None):
            raise OptionsError("a view is one of: polyscope's view JSON, an eye and a target, or a direction")
        if not 1.0 <= self.fov <= 170.0:
            raise OptionsError(f"a view's fov must be between 1 and 170 degrees, got {self.fov!r}")
        if self.ortho_height is not None and not 0.0 < self.ortho_height <= _LIMIT:
            raise OptionsError(f"a view's ortho_height must be positive, got {self.ortho_height!r}")
        if self.direction is not None:
            _check_horizontal(self.direction, f"a view's direction, {list(self.direction)}")
        if self.eye is not None:
            _check_horizontal(np.subtract(self.eye, self.target), f"a view's eye {list(self.eye)} seen from its target {list(self.target)}")

    @classmethod
    def from_dict(cls, d, what: str = "view") -> "View":
        """Parse ``{"polyscope": {...}}``, ``{"eye": [x, y, z], "target": [x, y, z]}`` or
        ``{"direction": [x, y, z]}``, each with an optional ``"fov"`` (degrees) and, orthographic, an
        ``"ortho_height"`` (world units from the image's bottom to its top)."""
        if not isinstance(d, dict):
            raise OptionsError(f"{what} must be an object with {', '.join(_VIEW_KEYS)}, got {d!r}")
        check_keys(d, _VIEW_KEYS, what)
        fov = d.get("fov", DEFAULT_FOV)
        if isinstance(fov, bool) or not isinstance(fov, (int, float)) or not 1.0 <= fov <= 170.0:
            raise OptionsError(f"{what}: fov must be a number of degrees between 1 and 170, got {fov!r}")
        given = [k for k in ("polyscope", "direction") if k in d] + (["eye/target"] if "eye" in d or "target" in d
                                                                   else [])
        if len(given) != 1:
            raise OptionsError(f"{what}: give one of polyscope (view JSON), eye and target, or direction; "
                               f"got {', '.join(given) or 'none'}")
        ortho = d.get("ortho_height")
        if ortho is not None and not finite_number(ortho, f"{what}.ortho_height", _LIMIT) > 0:
            raise OptionsError(f"{what}.ortho_height must be positive, got {shown(ortho)}")
        ortho = None if ortho is None else float(ortho)
        if "polyscope" in d:
            return cls(float(fov), _polyscope_view(d["polyscope"], f"{what}.polyscope"), ortho_height=ortho)
        try:
            if "direction" in d:
                return cls(float(fov), direction=finite_numbers(d["direction"], 3, f"{what}.direction", _LIMIT),
                           ortho_height=ortho)
            return cls(float(fov), eye=finite_numbers(d.get("eye"), 3, f"{what}.eye", _LIMIT),
                       target=finite_numbers(d.get("target"), 3, f"{what}.target", _LIMIT), ortho_height=ortho)
        except OptionsError as e:
            raise OptionsError(str(e) if str(e).startswith(what) else f"{what}: {e}") from None

    def to_dict(self) -> dict:
        """The JSON form :meth:`from_dict` reads."""
        if self.polyscope is not None:
            d = {"polyscope": self.polyscope, "fov": self.fov}
        elif self.direction is not None:
            d = {"direction": list(self.direction), "fov": self.fov}
        else:
            d = {"eye": list(self.eye), "target": list(self.target), "fov": self.fov}
        return d if self.ortho_height is None else {**d, "ortho_height": self.ortho_height}

    @property
    def orthographic(self) -> bool:
        """Whether :func:`restore` draws this view orthographically."""
        return self.ortho_height is not None or (self.polyscope or {}).get("projectionMode") == "Orthographic"

    def resolved(self, low, high, aspect: float) -> "View":
        """A direction view as an eye and a target framing the box ``[low, high]``; other views unchanged."""
        if self.direction is None:
            return self
        return replace(framing(low, high, self.fov, aspect, self.direction), ortho_height=self.ortho_height)

    def orbit(self, degrees: float, center) -> "View":
        """This camera turned by ``degrees`` about the vertical (+y) axis through ``center``, looking at it
        (a direction view must be :meth:`resolved` first)."""
        eye, _ = self.eye_and_target()
        a = np.radians(degrees)
        rot = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
        center = np.asarray(center, dtype=np.float64)
        return View(self.fov, eye=tuple((rot @ (eye - center) + center).tolist()), target=tuple(center.tolist()),
                    ortho_height=self.ortho_height)

    def eye_and_target(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera position and a point it looks at, ``(3,)`` each (from the view matrix for polyscope views)."""
        if self.direction is not None:
            raise OptionsError("a direction view has no camera position until it is resolved against a scene box")
        if self.polyscope is None:
            return np.array(self.eye, dtype=np.float64), np.array(self.target, dtype=np.float64)
        M = np.array(self.polyscope["viewMat"], dtype=np.float64).reshape(4, 4)
        R, t = M[:3, :3], M[:3, 3]
        eye = -R.T @ t
        return eye, eye - R[2]  # the camera looks down its -z axis


def _polyscope_view(d, what: str) -> dict:
    """Polyscope's view JSON ``d`` checked, without the window size.

    ``set_view_from_json`` ignores, without a word, JSON it cannot read (a ``NaN``, which is not JSON, or a missing
    ``viewMat``), and takes any matrix (all zeros: white images); so every number must be finite, the clip planes
    ordered and ``viewMat`` a camera (a rotation and a translation).
    """
    if not isinstance(d, dict):
        raise OptionsError(f"{what} must be polyscope's view JSON object (ps.get_view_as_json()), got {shown(d)}")
    check_keys(d, _POLYSCOPE_KEYS, what, "key")
    M = np.array(finite_numbers(d.get("viewMat"), 16, f"{what}.viewMat", _LIMIT)).reshape(4, 4)
    R = M[:3, :3]
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-4) and np.linalg.det(R) > 0 and np.allclose(M[3], [0, 0, 0, 1])):
        raise OptionsError(f"{what}.viewMat is not a camera: its rows must be a rotation and a translation, then "
                           f"0 0 0 1")
    for key in ("nearClip", "farClip", "fov"):
        if key in d and not finite_number(d[key], f"{what}.{key}", _LIMIT) > 0:
            raise OptionsError(f"{what}.{key} must be positive, got {shown(d[key])}")
    if d.get("nearClip", 0.0) >= d.get("farClip", math.inf):
        raise OptionsError(f"{what}: nearClip must be less than farClip, got {d['nearClip']!r} and {d['farClip']!r}")
    if "viewCenter" in d:
        finite_numbers(d["viewCenter"], 3, f"{what}.viewCenter", _LIMIT)
    for key in _POLYSCOPE_NAMES:
        if key in d and not isinstance(d[key], str):
            raise OptionsError(f"{what}.{key} must be a string, got {shown(d[key])}")
    if d.get("projectionMode", "Perspective") not in _PROJECTION_MODES:  # "Ortho" was drawn in perspective
        raise OptionsError(f"{what}.projectionMode must be {' or '.join(map(repr, _PROJECTION_MODES))}, got "
                           f"{shown(d['projectionMode'])}")
    return {k: v for k, v in d.items() if k not in _WINDOW_KEYS}


def _check_horizontal(v, what: str) -> None:
    """Refuse a zero or vertical line of sight: polyscope keeps +y up, and looking along it has no image plane."""
    horizontal = float(np.hypot(v[0], v[2]))
    length = float(np.hypot(horizontal, v[1]))  # hypot does not overflow where a sum of squares would
    if length == 0.0:
        raise OptionsError(f"{what}: no line of sight (zero length)")
    if horizontal < 1e-6 * length:
        raise OptionsError(f"{what}: the line of sight cannot be vertical (the camera keeps +y up; tilt it a little)")


def shown_half_height() -> float | None:
    """Half the world height polyscope's orthographic view spans now (:attr:`app.camera.Camera.ortho_half_height`,
    from the field of view and the scene's length scale); ``None`` in a perspective view."""
    if ps.get_view_projection_mode() != "orthographic":
        return None
    return ortho_half_height(ps.get_length_scale(), ps.get_vertical_fov_degrees())


def camera() -> Camera:
    """Polyscope's current view, perspective or orthographic, as a :class:`app.camera.Camera`."""
    w, h = ps.get_window_size()
    return Camera(np.array(ps.get_camera_view_matrix(), dtype=np.float64), float(ps.get_vertical_fov_degrees()),
                  int(w), int(h), shown_half_height())


def ortho_fov_for(half_height: float) -> float:
    """The field of view at which polyscope's orthographic view spans ``half_height`` at the scene's length scale."""
    return ortho_fov(ps.get_length_scale(), half_height)


def capture() -> View:
    """The current polyscope camera as a :class:`View` (polyscope's JSON plus the field of view, and, orthographic,
    the world height the window spans)."""
    d = json.loads(ps.get_view_as_json())
    half = shown_half_height()
    # The keys a preset takes back (another polyscope version may write more; they were saved, then refused).
    return View(float(ps.get_vertical_fov_degrees()), {k: v for k, v in d.items()
                                                       if k in _POLYSCOPE_KEYS and k not in _WINDOW_KEYS},
                ortho_height=None if half is None else 2.0 * half)


def restore(view: View) -> None:
    """Put polyscope's camera where ``view`` says, field of view included (a direction view frames
    polyscope's current scene box in the current window)."""
    if view.direction is not None:
        w, h = ps.get_window_size()
        view = view.resolved(*ps.get_bounding_box(), aspect=w / max(h, 1))
    if view.polyscope is not None:
        # With the field of view: polyscope ignores view JSON without its "fov" (a hand-written view, or one of an
        # earlier capture), and a field of view given outside it takes precedence anyway.
        ps.set_view_from_json(json.dumps({**view.polyscope, "fov": view.fov}))
    else:
        ps.look_at(view.eye, view.target)
    ps.set_view_projection_mode("orthographic" if view.orthographic else "perspective")
    ps.set_vertical_fov_degrees(view.fov if view.ortho_height is None else ortho_fov_for(view.ortho_height / 2.0))


#: polyscope's near clip plane, as a ratio of the scene's length scale (its default).
NEAR_CLIP = 0.005


def fit_near_clip(low, high) -> None:
    """Put polyscope's near clip plane at half the depth of the box ``[low, high]``'s nearest corner, never nearer
    than its default (:data:`NEAR_CLIP`, where orthographic views keep it: their depth is linear).

    polyscope places its near plane at a fixed ratio (0.005) of the scene's length scale, and its far plane at a
    ratio (20) of the eye's distance to the view centre (measured: a quad 10 units away behind a near ratio of 0.5
    shows at length scale 19 and is clipped at 21). A distant eye (a telephoto figure: 80 units from a 1-unit scene
    at a field of view of 1.2 degrees) then leaves the depth buffer no precision over the scene, and silhouettes
    speckle with depth noise (162 noisy pixels where a view 8 units away had 6; 3 with the plane moved).
    """
    d, cam = json.loads(ps.get_view_as_json()), camera()
    nearest = float(((box_corners(low, high) - cam.position) @ cam.look).min())
    # Set for every view, from polyscope's own ratio up: a ratio left from a distant view clipped the next one away.
    ratio = NEAR_CLIP if cam.orthographic else max(NEAR_CLIP, 0.5 * nearest / ps.get_length_scale())
    if ratio != d["nearClip"]:
        fov = ps.get_vertical_fov_degrees()
        ps.set_view_from_json(json.dumps({**d, "nearClip": ratio}))
        ps.set_vertical_fov_degrees(fov)


def framing(low, high, fov: float = 30.0, aspect: float = 4.0 / 3.0, direction=DEFAULT_DIRECTION,
            fill: float = 0.85) -> View:
    """A view of the box ``[low, high]`` from ``direction`` that fits its eight corners in the image
    (:func:`app.camera.fit_view` with the whole image free).

    Parameters
    ----------
    low, high : (3,) float
    fov : float
        Vertical field of view, degrees.
    aspect : float
        Width over height of the image.
    direction : (3,) float
        From the box centre towards the camera (not vertical).
    fill : float
        The corners stay within this fraction of the image's width and height, centred.
    """
    corners = box_corners(low, high)
    # fit_view takes pixels and counts a side below one pixel as one (a minimized window): given (aspect, 1) a
    # portrait image was framed as a square, and the critter's head and tail ran off a 200 x 800 image.
    eye, target = fit_view(corners, direction, fov, 1000.0 * aspect, 1000.0, margin=(1.0 - fill) / 2.0)
    return View(float(fov), eye=tuple(eye.tolist()), target=tuple(target.tolist()))


def fix_extents(low, high) -> None:
    """Pin polyscope's scene extents to the box ``[low, high]``: bounding box, and length scale its diagonal."""
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    ps.set_automatically_compute_scene_extents(False)
    ps.set_bounding_box(low, high)
    ps.set_length_scale(float(np.linalg.norm(high - low)))


_requested: list[View] = []


def request(view: View) -> None:
    """Ask the window to show ``view`` at its next :func:`take_request` (replaces an earlier request)."""
    _requested[:] = [view]


def take_request() -> bool:
    """Restore the requested view, if any; ``True`` if one was restored."""
    if not _requested:
        return False
    restore(_requested.pop())
    return True
