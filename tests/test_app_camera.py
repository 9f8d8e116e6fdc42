"""Screen-space picking and dragging math (no window)."""
from __future__ import annotations

import numpy as np

import pytest

from app.camera import (MIN_BAND_PX, Camera, Drag, fit_ortho_view, fit_view, label_anchors, ortho_fov, ortho_half_height,
                        pick, spread_labels)
from njf.shapes import critter


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """A world-to-view matrix (OpenGL convention: the camera looks down -z)."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    f = (target - eye) / np.linalg.norm(target - eye)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    M = np.eye(4)
    M[0, :3], M[1, :3], M[2, :3] = s, u, -f
    M[:3, 3] = -M[:3, :3] @ eye
    return M


CAM = Camera(look_at([0.3, 0.4, 3.0], [0.0, 0.0, 0.0]), 45.0, 1280, 800)
#: The same view, orthographic: polyscope's projection for a scene of length scale 1.3 at a 30 degree field of view.
ORTHO = Camera(CAM.view, 30.0, 1280, 800, ortho_half_height(1.3, 30.0))


def glm_ortho_pixels(camera: Camera, P: np.ndarray, length_scale: float) -> np.ndarray:
    """Pixels ``(k, 2)`` of ``P`` ``(k, 3)`` through polyscope's orthographic matrix (``glm::ortho(-horiz, horiz,
    -vert, vert, near, far)``, ``vert = 2 L tan(fov / 2)``), the viewport's y flipped to ImGui's top-left origin."""
    vert = 2.0 * length_scale * np.tan(np.radians(camera.fov_deg) / 2.0)
    horiz, near, far = vert * camera.width / camera.height, 0.005 * length_scale, 20.0 * length_scale
    M = np.diag([1.0 / horiz, 1.0 / vert, -2.0 / (far - near), 1.0])
    M[2, 3] = -(far + near) / (far - near)
    ndc = (M @ camera.view @ np.c_[P, np.ones(len(P))].T).T
    ndc = ndc[:, :2] / ndc[:, 3:]
    return np.stack([(ndc[:, 0] + 1.0) / 2.0 * camera.width, (1.0 - ndc[:, 1]) / 2.0 * camera.height], axis=1)


def test_orthographic_projection_is_polyscopes_and_its_rays_are_parallel():
    P = np.random.default_rng(1).uniform(-0.5, 0.5, (20, 3))
    px, depth = ORTHO.project(P)
    np.testing.assert_allclose(px, glm_ortho_pixels(ORTHO, P, 1.3), atol=1e-9)
    np.testing.assert_allclose(depth, CAM.project(P)[1], atol=1e-12)  # depth is the same for both projections
    for p, (x, y) in zip(P, px):
        np.testing.assert_array_equal(ORTHO.ray(x, y), ORTHO.look)
        o = ORTHO.origin(x, y)
        np.testing.assert_allclose(o + ((p - o) @ ORTHO.look) * ORTHO.look, p, atol=1e-12)  # the ray meets p
        np.testing.assert_allclose(ORTHO.project(o)[0][0], [x, y], atol=1e-9)
        np.testing.assert_allclose(ORTHO.on_plane(x, y, p, np.array([0.0, 0.0, 1.0])), p, atol=1e-12)
    # one pixel is the same world length at every depth: the window's height over its pixels
    np.testing.assert_allclose(ORTHO.pixel_size(np.array([0.1, 3.0, 50.0])), 2 * ORTHO.ortho_half_height / 800)
    assert ORTHO.pixel_size(7.0) == pytest.approx(2 * ORTHO.ortho_half_height / 800)
    assert not CAM.orthographic and ORTHO.orthographic


def test_project_and_ray_agree():
    P = np.random.default_rng(0).uniform(-0.5, 0.5, (20, 3))
    px, depth = CAM.project(P)
    assert (depth > 0).all()
    for p, (x, y) in zip(P, px):
        d = (p - CAM.position) / np.linalg.norm(p - CAM.position)
        np.testing.assert_allclose(CAM.ray(x, y), d, atol=1e-12)
    np.testing.assert_allclose(CAM.project(np.zeros(3))[0], [[640.0, 400.0]], atol=1e-9)  # looks at the origin


def test_a_name_stands_right_of_its_spheres_outline_and_only_in_view():
    r = 0.05
    inside = np.array([[0.1, 0.2, 0.0], [-0.3, 0.0, 0.4]])
    behind = CAM.position - 1.0 * CAM.look  # would project mirrored onto the window
    beyond = CAM.position + 1.0 * CAM.look + 10.0 * np.cross(CAM.look, [0.0, 1.0, 0.0])  # off the window's side
    anchors, shown = label_anchors(CAM, np.vstack([inside, behind, beyond]), r, gap_px=4.0)
    assert shown.tolist() == [True, True, False, False]
    px, depth = CAM.project(inside)
    np.testing.assert_allclose(anchors[:2, 1], px[:, 1], atol=1e-9)  # at the centre's height
    np.testing.assert_allclose(anchors[:2, 0] - px[:, 0], CAM._focal * r / depth + 4.0, atol=1e-9)


def test_overlapping_names_move_down_until_none_overlaps():
    corners = np.array([[0.0, 0.0], [10.0, 5.0], [100.0, 0.0], [12.0, 9.0], [5.0, 60.0]])
    sizes = np.tile([40.0, 14.0], (5, 1))
    placed = spread_labels(corners, sizes)
    # the second and fourth overlapped the first: each moves just below the boxes above it, x kept
    np.testing.assert_array_equal(placed, [[0, 0], [10, 14], [100, 0], [12, 28], [5, 60]])
    for i in range(5):
        for j in range(i):
            apart = (np.abs(placed[i] - placed[j]) >= sizes[0]).any()
            assert apart, (i, j)


def test_on_plane_meets_only_planes_in_front_across_the_ray():
    cam = Camera(np.eye(4), 90.0, 100, 100)  # at the origin looking down -z: the centre's ray is exactly (0, 0, -1)
    np.testing.assert_array_equal(cam.on_plane(50, 50, np.array([0.0, 0.0, -2.0]), np.array([0.0, 0.0, 1.0])),
                                  [0.0, 0.0, -2.0])
    assert cam.on_plane(50, 50, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])) is None  # behind the camera
    assert cam.on_plane(50, 50, np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0])) is None  # along the ray


@pytest.mark.parametrize("cam", [CAM, ORTHO], ids=["perspective", "orthographic"])
def test_pick_takes_the_nearest_sphere_under_the_mouse(cam):
    near = cam.position + 1.0 * cam.look
    far = cam.position + 2.0 * cam.look
    centers = np.array([far, near, [5.0, 5.0, 5.0]])
    assert pick(cam, centers, 0.02, 640, 400, 0.0) == 1
    r_px = 0.02 / cam.pixel_size(2.0)  # the far sphere's radius in pixels
    assert pick(cam, centers[[0, 2]], 0.02, 640 + 0.9 * r_px, 400, 0.0) == 0  # inside the far sphere's outline
    assert pick(cam, centers[[0]], 0.02, 640 + 1.1 * r_px, 400, 0.0) is None
    assert pick(cam, centers[[0]], 0.02, 640 + 1.1 * r_px, 400, 0.2 * r_px) == 0  # within the slack
    behind = cam.position - cam.look
    assert pick(cam, behind[None], 0.02, 640, 400, 50.0) is None


@pytest.mark.parametrize("cam", [CAM, ORTHO], ids=["perspective", "orthographic"])
def test_drag_follows_the_mouse_in_the_plane_and_in_depth(cam):
    target = np.array([0.1, -0.1, 0.2])
    (x, y), = cam.project(target)[0]
    drag = Drag(cam, target, x + 3, y - 2)  # grabbed off-centre: the grabbed point stays under the mouse
    p = drag.move(x + 103, y + 48)
    np.testing.assert_allclose(cam.project(p)[0][0], [x + 100, y + 50], atol=1e-9)
    assert abs((p - target) @ cam.look) < 1e-12
    np.testing.assert_allclose(drag.move(x + 103, y + 48, depth_mode=True), p)  # switching modes does not jump
    q = drag.move(x + 150, y + 28, depth_mode=True)  # 20 pixels up, sideways ignored
    depth = (p - cam.position) @ cam.look
    np.testing.assert_allclose(q - p, 20 * cam.pixel_size(depth) * cam.look, atol=1e-12)
    r = drag.move(x + 160, y + 28)  # back to the plane (through q) without a jump
    np.testing.assert_allclose((r - q) @ cam.look, 0.0, atol=1e-12)
    assert np.linalg.norm(r - q) < 12 * cam.pixel_size(depth)


@pytest.mark.parametrize("size, panels", [((1280, 720), (320, 390)), ((1920, 1080), (320, 390)), ((800, 800), (0, 0)),
                                          ((600, 700), (320, 390)), ((900, 600), (320, 390)),
                                          ((470, 600), (160, 160)), ((469, 600), (160, 160))])  # bands of 150, 149
@pytest.mark.parametrize("ortho", [False, True], ids=["perspective", "orthographic"])
def test_fit_view_fills_the_band_between_the_panels(size, panels, ortho):
    """Every vertex projects inside the free band less its margin, some touch its bounds (as close as it
    goes, or, orthographic, as large as it zooms), and the points are centred in the band: the viewer's default
    framing of the critter."""
    V, _ = critter("coarse")
    w, h = size
    left, right = panels if w - sum(panels) >= MIN_BAND_PX else (0, 0)  # a window too narrow ignores the panels
    if ortho:
        eye, target, half = fit_ortho_view(V, (0.0, 0.25, 1.0), w, h, *panels, margin=0.05)
        cam = Camera(look_at(eye, target), 30.0, w, h, half)
    else:
        eye, target = fit_view(V, (0.0, 0.25, 1.0), 30.0, w, h, *panels, margin=0.05)
        cam = Camera(look_at(eye, target), 30.0, w, h)
    np.testing.assert_allclose(cam.look, -np.array([0.0, 0.25, 1.0]) / np.hypot(0.25, 1.0), atol=1e-12)
    px, depth = cam.project(V)
    assert (depth > 0).all()
    band = w - left - right
    lo, hi = px.min(axis=0), px.max(axis=0)
    bounds_lo, bounds_hi = np.array([left + 0.05 * band, 0.05 * h]), np.array([w - right - 0.05 * band, 0.95 * h])
    assert (lo >= bounds_lo - 1e-6).all() and (hi <= bounds_hi + 1e-6).all()
    assert np.isclose(lo, bounds_lo, atol=0.5).any() or np.isclose(hi, bounds_hi, atol=0.5).any()  # tight
    # centred: the empty space before and after the points along each axis is the same, but for perspective
    before, after = lo - bounds_lo, bounds_hi - hi
    slack = 1e-6 if ortho else 0.01 * np.array([band, h])
    assert (np.abs(before - after) < slack + 1e-6).all(), (before, after)


def test_an_orthographic_fit_zooms_by_the_field_of_view_alone():
    """The zoom an orthographic fit asks for, as polyscope's field of view, spans the half height it computed;
    and a flat point set (a patch seen edge-on) is zoomed by its other axis, not to infinity."""
    V, _ = critter("coarse")
    _, _, half = fit_ortho_view(V, (0.0, 0.25, 1.0), 1280, 720, 320, 390)
    fov = ortho_fov(1.7, half)
    assert 1.0 < fov < 170.0 and ortho_half_height(1.7, fov) == pytest.approx(half, rel=1e-12)
    flat = np.c_[np.linspace(-1.0, 1.0, 9), np.zeros(9), np.zeros(9)]  # along x, seen from the front
    eye, target, half = fit_ortho_view(flat, (0.0, 0.0, 1.0), 800, 600, margin=0.0)
    assert half == pytest.approx(2.0 / 800 * 600 / 2)  # the 2-unit line fills the width
    assert eye[2] > 0.0 and np.isfinite(eye).all()


def test_fit_view_of_a_minimized_window_returns():
    """A minimized window reports 0 x 0 pixels: no band to fit into, and the fit used to search forever."""
    V, _ = critter("coarse")
    for size in ((0, 0), (0, 720), (1, 1)):
        eye, target = fit_view(V, (0.0, 0.25, 1.0), 30.0, *size, 320, 390)
        assert np.isfinite(eye).all() and np.isfinite(target).all()
        assert np.linalg.norm(eye - target) > np.ptp(V, axis=0).max()  # behind the whole mesh
        eye, target, half = fit_ortho_view(V, (0.0, 0.25, 1.0), *size, 320, 390)
        assert np.isfinite(eye).all() and np.isfinite(target).all() and 0.0 < half < np.inf
        assert (Camera(look_at(eye, target), 30.0, *size, half).project(V)[1] > 0).all()  # in front of the mesh
