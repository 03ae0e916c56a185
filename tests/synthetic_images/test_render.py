"""Exactness of the renderer against Camera.project and against brute-force references."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import gaussian_filter, map_coordinates
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibration.camera import Camera
from synthetic_images.render import (
    INK,
    PAPER,
    CameraRenderer,
    Capsule,
    Plane,
    RenderError,
    Sphere,
    Texture,
    charuco_texture,
    finish,
    point_visibility,
    tag_texture,
)

W, H = 400, 300
K = np.array([[330.0, 0.0, 201.3], [0.0, 330.0, 148.6], [0.0, 0.0, 1.0]])
STRONG = [-0.3, 0.08, 0.0012, -0.0007, 0.0]     # k1 = -0.3, small tangential


@pytest.fixture(scope="module")
def strong_camera():
    return Camera("cam", (W, H), K, STRONG, np.zeros(3), np.zeros(3))


@pytest.fixture(scope="module")
def strong_renderer(strong_camera):
    return CameraRenderer(strong_camera, supersample=2)


def _pose(angles_deg, centre, local_centre):
    R = Rotation.from_euler("xyz", angles_deg, degrees=True).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(centre) - R @ np.asarray(local_centre)
    return T


def symmetric_corners(gray, guesses, sigma=1.0, radius=5.0):
    """X-junction locations by point symmetry: an X-junction of two straight edges is even
    about its centre (opposite sectors share a colour), whatever the angle between the
    edges; find c minimising sum_d (I(c + d) - I(c - d))^2 on the Gaussian-smoothed image."""
    g = gaussian_filter(np.asarray(gray, float), sigma, mode="nearest")
    r = np.arange(-radius, radius + 0.01, 0.5)
    dx, dy = np.meshgrid(r, r)
    keep = (dx ** 2 + dy ** 2 <= radius ** 2) & ((dy > 0) | ((dy == 0) & (dx > 0)))
    dx, dy = dx[keep], dy[keep]
    w = np.exp(-(dx ** 2 + dy ** 2) / (2 * (radius / 2) ** 2))
    out = []
    for p in np.asarray(guesses, float):
        def res(c):
            a = map_coordinates(g, [c[1] + dy, c[0] + dx], order=3, mode="nearest")
            b = map_coordinates(g, [c[1] - dy, c[0] - dx], order=3, mode="nearest")
            return (a - b) * w
        out.append(least_squares(res, p, xtol=1e-10, ftol=1e-12).x)
    return np.array(out)


@pytest.fixture(scope="module")
def plain_renderer(strong_camera):
    return CameraRenderer(strong_camera, supersample=1)


@pytest.mark.parametrize("angles, depth, legacy, supersample", [
    ((35.0, 10.0, 15.0), 0.26, False, 2),
    ((-20.0, 55.0, -5.0), 0.26, True, 2),
    ((60.0, 0.0, 30.0), 0.22, False, 1),
    ((-45.0, -25.0, 60.0), 0.24, False, 1),
])
def test_charuco_corners_match_projection(strong_camera, strong_renderer, plain_renderer, angles,
                                          depth, legacy, supersample):
    renderer = strong_renderer if supersample == 2 else plain_renderer
    squares, sq, ml = (5, 4), 0.04, 0.03
    tex = charuco_texture(squares, sq, ml, "DICT_5X5_100", legacy=legacy)
    board = cv2.aruco.CharucoBoard(squares, sq, ml,
                                   cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100))
    board.setLegacyPattern(legacy)
    obj = np.array(board.getChessboardCorners())
    T = _pose(angles, [0.0, 0.0, depth], [squares[0] * sq / 2, squares[1] * sq / 2, 0.0])
    img = renderer.render([Plane(T, tex)])
    true = strong_camera.project(obj @ T[:3, :3].T + T[:3, 3])
    ok = np.all((true > 12) & (true < [W - 12, H - 12]), axis=1)
    assert ok.sum() >= 8
    gray = cv2.cvtColor(finish(img), cv2.COLOR_BGR2GRAY)
    found = symmetric_corners(gray, true[ok] + 0.4)
    err = np.linalg.norm(found - true[ok], axis=1)
    # 0.05 px RMS: the exactness the detection-accuracy work relies on
    assert np.sqrt(np.mean(err ** 2)) < 0.05
    # ... and OpenCV decodes the board with its layout (legacy or not)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    assert ids is not None and len(ids) >= 6


def test_charuco_texture_follows_opencv_image():
    """The texture agrees with OpenCV's own board image (sampled at its pixel centres)."""
    squares, sq, ml = (5, 4), 0.04, 0.028
    for legacy in (False, True):
        tex = charuco_texture(squares, sq, ml, "DICT_4X4_50", legacy=legacy, margin=0.0)
        board = cv2.aruco.CharucoBoard(squares, sq, ml,
                                       cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
        board.setLegacyPattern(legacy)
        ppm = 2500  # pixels per metre: 100 px squares
        cv_img = board.generateImage((squares[0] * 100, squares[1] * 100), marginSize=0, borderBits=1)
        yy, xx = np.mgrid[0:cv_img.shape[0], 0:cv_img.shape[1]]
        colour, _ = tex.lookup((xx + 0.5) / ppm, (yy + 0.5) / ppm)
        ours = colour[..., 0] > 0.5
        theirs = cv_img > 127
        # OpenCV rounds marker edges to whole pixels: allow the 1-px rims of the cells
        assert np.mean(ours != theirs) < 0.02


def test_inverted_board_is_the_negative_print():
    args = ((4, 3), 0.03, 0.022, "DICT_4X4_50")
    normal = charuco_texture(*args, margin=0.0)
    inverted = charuco_texture(*args, inverted=True, margin=0.0)
    np.testing.assert_array_equal(normal.xs, inverted.xs)
    np.testing.assert_allclose(normal.colour + inverted.colour, PAPER + INK)


def _brute_force(camera, T, tex, box, n=12, seed=0):
    """Reference: stratified jittered point samples per pixel, each back-projected through
    Camera.undistort, intersected with the plane and looked up in the texture (no filter)."""
    rng = np.random.default_rng(seed)
    r0, r1, c0, c1 = box
    ys, xs = np.mgrid[r0:r1, c0:c1].astype(float)
    acc = np.zeros(ys.shape)
    R, o = T[:3, :3], T[:3, 3]
    for i in range(n):
        for j in range(n):
            jit = rng.random((2,) + ys.shape)
            px = np.stack([xs - 0.5 + (i + jit[0]) / n, ys - 0.5 + (j + jit[1]) / n], axis=-1)
            xy = camera.undistort(px)
            d = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)
            t = (R[:, 2] @ o) / (d @ R[:, 2])
            p = d * t[..., None] - o
            colour, alpha = tex.lookup(p @ R[:, 0], p @ R[:, 1])
            acc += colour[..., 0] * alpha
    return acc / n ** 2


def _register(img, ref):
    """Sub-pixel shift (dx, dy) of `img` relative to `ref` by Lucas-Kanade iterations."""
    gy, gx = np.gradient(ref)
    shift = np.zeros(2)
    yy, xx = np.mgrid[0:ref.shape[0], 0:ref.shape[1]].astype(float)
    inner = (slice(3, -3), slice(3, -3))
    for _ in range(10):
        moved = map_coordinates(img, [yy + shift[1], xx + shift[0]], order=3, mode="nearest")
        A = np.stack([gx[inner].ravel(), gy[inner].ravel()], axis=1)
        b = (ref - moved)[inner].ravel()
        step = np.linalg.lstsq(A, b, rcond=None)[0]
        shift += step
        if np.abs(step).max() < 1e-5:
            break
    return shift


@pytest.mark.parametrize("angles", [(40.0, 20.0, 10.0), (-30.0, -50.0, 70.0)])
def test_tag_matches_brute_force_warp(strong_camera, strong_renderer, angles):
    tex = tag_texture("DICT_4X4_50", 7, 0.05)
    T = _pose(angles, [0.08, -0.05, 0.28], [0.0, 0.0, 0.0])
    img = strong_renderer.render([Plane(T, tex, shaded=False)])[..., 0] / 255.0
    px = strong_camera.project(np.array([[x, y, 0.0] for x in (-0.03, 0.03) for y in (-0.03, 0.03)])
                               @ T[:3, :3].T + T[:3, 3])
    box = (int(px[:, 1].min()) - 4, int(px[:, 1].max()) + 5, int(px[:, 0].min()) - 4,
           int(px[:, 0].max()) + 5)
    ref = _brute_force(strong_camera, T, tex, box)
    patch = img[box[0]:box[1], box[2]:box[3]]
    shift = _register(patch, ref)
    assert np.all(np.abs(shift) < 0.05)          # px: the renderer puts the tag where the lens does
    # the grey levels agree too, up to the reference's own sampling noise (1/144 per sample)
    assert np.sqrt(np.mean((patch - ref) ** 2)) < 0.02


def _sphere_centroid(camera, centre, radius, n=2000):
    """Exact image centroid of a sphere: the area centroid of its outline, which is the
    distorted image of the circle where the cone from the camera centre touches the sphere."""
    C = np.asarray(camera.center)
    axis = centre - C
    dist = np.linalg.norm(axis)
    e = axis / dist
    p = np.cross(e, [0.0, 0.0, 1.0] if abs(e[2]) < 0.9 else [1.0, 0.0, 0.0])
    p /= np.linalg.norm(p)
    q = np.cross(e, p)
    sin_a = radius / dist
    cos_a = np.sqrt(1 - sin_a ** 2)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rays = cos_a * e + sin_a * (np.cos(phi)[:, None] * p + np.sin(phi)[:, None] * q)
    outline = camera.project(C + rays * dist * cos_a)
    x, y = outline[:, 0], outline[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    area = cross.sum() / 2
    return np.array([((x + x1) * cross).sum(), ((y + y1) * cross).sum()]) / (6 * area)


@pytest.mark.parametrize("centre", [[0.0, 0.0, 0.6], [0.33, 0.22, 0.5], [-0.3, 0.2, 0.6]])
def test_sphere_centroid(strong_camera, strong_renderer, centre):
    centre = np.array(centre)
    radius = 0.03
    img = strong_renderer.render([Sphere(centre, radius, (0.1, 0.9, 0.2))])
    hsv = cv2.cvtColor(finish(img), cv2.COLOR_BGR2HSV)
    mask = (hsv[..., 1] > 100) & (hsv[..., 2] > 40)
    ys, xs = np.nonzero(mask)
    found = np.array([xs.mean(), ys.mean()])
    expected = _sphere_centroid(strong_camera, centre, radius)
    assert np.linalg.norm(found - expected) < 0.3     # px, blob-detector accuracy budget


def test_retro_reflective_spheres_under_a_short_exposure(strong_camera):
    """Ring lights and a short exposure: a retro-reflective sphere stays bright whatever the
    scene's light (1 - 0.3 (1 - cos) of its colour, saturated) over its exact silhouette;
    everything the scene's light shades is dimmed by the exposure."""
    from synthetic_images.exact import polygon_centroid_area, sphere_outline
    from synthetic_images.render import RETRO_FALLOFF

    dark = CameraRenderer(strong_camera, supersample=2, exposure=0.3)
    lit = CameraRenderer(strong_camera, supersample=2)
    centre, radius = np.array([0.05, -0.02, 0.55]), 0.02
    back = Plane(_pose((0.0, 0.0, 0.0), [0.0, 0.0, 0.8], [0.0, 0.0, 0.0]),
                 tag_texture("DICT_4X4_50", 3, 0.3))
    retro = finish(dark.render([back, Sphere(centre, radius, (1.3, 1.3, 1.3), retro=True)]))
    plain = finish(dark.render([back])).astype(float)
    assert plain.max() < 0.35 * finish(lit.render([back])).max()
    grey = retro[..., 0].astype(float)
    disc = grey >= 0.5 * (255.0 + plain.max())
    inner = cv2.erode(disc.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert grey[inner].min() >= 255 * 1.3 * (1 - RETRO_FALLOFF) - 5     # bright to the rim
    # coverage: the brightness above the dimmed background, over the sphere's
    alpha = np.clip((grey - plain[..., 0]) / (255.0 - plain[..., 0]), 0.0, 1.0)
    ys, xs = np.mgrid[0:H, 0:W]
    found = np.array([(alpha * xs).sum(), (alpha * ys).sum()]) / alpha.sum()
    expected, area = polygon_centroid_area(sphere_outline(strong_camera, centre, radius))
    assert np.linalg.norm(found - expected) < 0.1                     # px
    assert abs(alpha.sum() / area - 1) < 0.03
    with pytest.raises(RenderError, match="exposure"):
        CameraRenderer(strong_camera, exposure=0.0)


def test_capsule_occludes_tag_and_visibility_says_so(strong_camera, strong_renderer):
    tex = tag_texture("DICT_4X4_50", 3, 0.04)
    T = _pose((0.0, 0.0, 0.0), [0.0, 0.0, 0.5], [0.0, 0.0, 0.0])
    tag = Plane(T, tex)
    alone = strong_renderer.render([tag])
    cap = Capsule(np.array([-0.1, -0.2, 0.4]), np.array([0.1, 0.2, 0.4]), 0.04)
    both = strong_renderer.render([tag, cap])
    behind = strong_renderer.render([cap])
    centre_px = np.rint(strong_camera.project(T[:3, 3])).astype(int)
    r0, c0 = centre_px[1], centre_px[0]
    win = (slice(r0 - 4, r0 + 5), slice(c0 - 4, c0 + 5))
    assert np.abs(alone[win] - behind[win]).max() > 50       # the tag is there without the capsule
    np.testing.assert_allclose(both[win], behind[win], atol=1e-3)   # and hidden behind it
    corners = np.array([[-0.02, -0.02, 0], [0.02, -0.02, 0], [0.02, 0.02, 0], [-0.02, 0.02, 0]])
    pts = np.concatenate([[T[:3, 3]], corners @ T[:3, :3].T + T[:3, 3],
                          [[0.3, 0.0, 0.5]]])[None]
    normals = np.broadcast_to(-T[:3, 2], pts.shape)
    vis = point_visibility(strong_camera, pts, normals=normals,
                           capsules=(cap.a[None, None], cap.b[None, None], [cap.radius]),
                           plates=(T[None, None], [tex.extent]), owners=[("plate", 0)] * 5 + [None])
    assert not vis["visible"][0, 0] and not vis["unoccluded"][0, 0]
    assert vis["visible"][0, 5]
    # seen from behind, a tag does not face the camera
    flipped = point_visibility(strong_camera, pts, normals=-normals)
    assert not np.any(flipped["facing"][0, :5])


def test_back_of_plate_is_plain(strong_renderer):
    tex = tag_texture("DICT_4X4_50", 3, 0.06)
    T = _pose((180.0, 0.0, 0.0), [0.0, 0.0, 0.4], [0.0, 0.0, 0.0])   # print faces away
    img = strong_renderer.render([Plane(T, tex)])
    inner = img[140:160, 190:212]
    assert inner.std(axis=(0, 1)).max() < 1.0 and inner.mean() > 20


@settings(max_examples=30, deadline=None)
@given(st.floats(-0.02, 0.07), st.floats(-0.02, 0.05), st.floats(1e-4, 0.02), st.floats(1e-4, 0.02))
def test_texture_box_filter_is_exact(u, v, hu, hv):
    rng = np.random.default_rng(3)
    xs = np.sort(np.concatenate([[0.0, 0.05], rng.uniform(0.0, 0.05, 6)]))
    ys = np.sort(np.concatenate([[0.0, 0.03], rng.uniform(0.0, 0.03, 4)]))
    colour = rng.random((ys.size - 1, xs.size - 1, 3))
    alpha = rng.random((ys.size - 1, xs.size - 1))
    tex = Texture(xs, ys, colour, alpha)
    got = tex.sample(np.array([u]), np.array([v]), np.array([hu]), np.array([hv]))[0]
    # reference: midpoint rule on a fine grid (error ~ cell-boundary crossings / 400)
    n = 400
    gu = u - hu + (np.arange(n) + 0.5) * 2 * hu / n
    gv = v - hv + (np.arange(n) + 0.5) * 2 * hv / n
    U, V = np.meshgrid(gu, gv)
    c, a = tex.lookup(U, V)
    want = np.concatenate([(c * a[..., None]).mean(axis=(0, 1)), [a.mean()]])
    np.testing.assert_allclose(got, want, atol=0.01)


def test_bad_input():
    cam = Camera("c", (64, 48), [[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]], [], np.zeros(3), np.zeros(3))
    with pytest.raises(RenderError, match="supersample"):
        CameraRenderer(cam, supersample=9)
    with pytest.raises(RenderError, match="increasing"):
        Texture([0.0, 0.0, 1.0], [0.0, 1.0], np.zeros((1, 2, 3)))
    with pytest.raises(RenderError, match="marker id"):
        tag_texture("DICT_4X4_50", 50, 0.05)
    with pytest.raises(RenderError, match="rng"):
        finish(np.zeros((4, 4, 3)), noise=2.0)


def test_visibility_plates_and_spheres(strong_camera, strong_renderer):
    """A tag behind another plate, or behind a sphere, is hidden (and not drawn); the
    carrier of a point never hides it."""
    tex = tag_texture("DICT_4X4_50", 5, 0.04)
    T_far = _pose((0.0, 0.0, 0.0), [0.0, 0.0, 0.6], [0.0, 0.0, 0.0])
    T_near = _pose((0.0, 0.0, 0.0), [0.01, 0.0, 0.4], [0.0, 0.0, 0.0])
    ball = Sphere(np.array([0.15, 0.0, 0.45]), 0.03, (0.2, 0.3, 0.9))
    pts = np.array([[T_far[:3, 3], T_near[:3, 3], [0.15 * 0.6 / 0.45, 0.0, 0.6], ball.centre]])
    normals = np.array([[-T_far[:3, 2], -T_near[:3, 2], [0.0, 0.0, -1.0], [np.nan] * 3]])
    vis = point_visibility(strong_camera, pts, normals=normals,
                           owners=[("plate", 0), ("plate", 1), None, ("sphere", 0)],
                           plates=(np.stack([T_far, T_near])[None], [tex.extent, tex.extent]),
                           spheres=(ball.centre[None, None], [ball.radius]))
    np.testing.assert_array_equal(vis["unoccluded"][0], [False, True, False, True])
    # the renderer agrees: the far tag's centre shows the near tag, not itself
    both = strong_renderer.render([Plane(T_far, tex), Plane(T_near, tex)])
    near = strong_renderer.render([Plane(T_near, tex)])
    c = np.rint(strong_camera.project(T_far[:3, 3])).astype(int)
    np.testing.assert_allclose(both[c[1], c[0]], near[c[1], c[0]], atol=1e-3)
