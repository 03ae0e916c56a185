"""Sphere blobs on exact renders of spheres through a distorting lens (synthetic_images.exact)."""

import numpy as np
import pytest

from calibration.camera import Camera
from capture.blobs import BlobError, Blobs, BlobTable, correct_sphere_centres, detect_blobs
from synthetic_images.exact import polygon_centroid_area, render_spheres, sphere_outline

K_WIDE = np.array([[700.0, 0, 640], [0, 700, 360], [0, 0, 1]])
DIST = [-0.2, 0.04, 0.0005, -0.0005, 0.0]


def _camera(distortion=DIST):
    return Camera.look_at("cam", (1280, 720), K_WIDE, [0.0, -3.0, 1.2], [0.0, 0.0, 1.0],
                          distortion=distortion)


def _on_ray(cam, px, depth):
    """Lab point at `depth` (m along the optical axis) on the ray of distorted pixel `px`."""
    xy = cam.undistort(np.asarray(px, float))
    return cam.rotation_matrix.T @ (np.array([*xy, 1.0]) * depth - cam.translation)


def _grid_spheres(cam, rng, depth=(0.8, 1.5), radius=0.0125, colours=((230, 230, 230),)):
    spheres = []
    for k, (u, v) in enumerate((u, v) for u in np.linspace(100, 1180, 8) for v in np.linspace(80, 640, 5)):
        S = _on_ray(cam, np.array([u, v]) + rng.uniform(-10, 10, 2), rng.uniform(*depth))
        spheres.append((S, radius, colours[k % len(colours)]))
    return spheres


def _nearest_error(found, truth):
    d = np.linalg.norm(found[:, None] - truth[None], axis=-1)
    return d.min(axis=1), d.argmin(axis=1)


def test_perspective_correction_matches_the_exact_silhouette():
    """Against the silhouette's exact centroid and area (the projected tangent circle, 4096-gon)."""
    rng = np.random.default_rng(0)
    for distortion in ([], DIST):
        cam = _camera(distortion)
        spheres = [(_on_ray(cam, [u, v], d), 0.0125, None)
                   for u, v, d in ((100, 80, 0.8), (1180, 640, 0.5), (640, 360, 1.0), (300, 600, 0.7))]
        spheres += [(_on_ray(cam, rng.uniform([0, 0], [1280, 720]), rng.uniform(0.4, 4)), 0.0125, None)
                    for _ in range(20)]
        outlines = [polygon_centroid_area(sphere_outline(cam, S, r)) for S, r, _ in spheres]
        cen = np.array([c for c, _ in outlines])
        area = np.array([a for _, a in outlines])
        truth = cam.project(np.array([S for S, _, _ in spheres]))
        shift = np.linalg.norm(cen - truth, axis=1)
        corrected = correct_sphere_centres(cam, cen, area)
        err = np.linalg.norm(corrected - truth, axis=1)
        assert shift.max() > 0.04                       # px: the effect being corrected
        assert err.max() < 2e-4                         # px: the 48-gon model vs the 4096-gon


def test_many_spheres_sub_pixel_centres():
    rng = np.random.default_rng(1)
    cam = _camera()
    spheres = _grid_spheres(cam, rng)
    img = render_spheres(cam, spheres, noise=1.5, seed=1)
    truth = cam.project(np.array([S for S, _, _ in spheres]))
    plain = detect_blobs(img, ["white"])
    found = detect_blobs(img, ["white"], camera=cam)
    assert len(found) == len(spheres) == 40 and found.n_rejected == 0
    err, idx = _nearest_error(found.centres, truth)
    assert sorted(idx) == list(range(40))               # one blob per sphere
    assert err.max() < 0.025                            # px (measured 0.017)
    err_plain, _ = _nearest_error(plain.centres, truth)
    assert np.sqrt(np.mean(err ** 2)) < 0.7 * np.sqrt(np.mean(err_plain ** 2))   # correction helps
    area = np.array([polygon_centroid_area(sphere_outline(cam, S, r))[1] for S, r, _ in spheres])
    # coverage-weighted area; the shaded rim unmixes a little low (measured -3 .. -5 %)
    np.testing.assert_allclose(found.areas, area[idx], rtol=0.1)


def test_colour_groups_are_kept():
    rng = np.random.default_rng(2)
    cam = _camera()
    paints = {"red": (40, 30, 220), "green": (60, 180, 40), "blue": (200, 70, 20), "white": (235, 235, 235)}
    spheres = _grid_spheres(cam, rng, depth=(1.5, 3.0), colours=tuple(paints.values()))
    img = render_spheres(cam, spheres, background=(60, 60, 60), noise=1.5, seed=2)
    truth = cam.project(np.array([S for S, _, _ in spheres]))
    found = detect_blobs(img, list(paints), camera=cam)
    assert found.groups == tuple(paints)
    assert len(found) == 40
    err, idx = _nearest_error(found.centres, truth)
    assert err.max() < 0.05                             # px; small spheres (3-6 px radius)
    np.testing.assert_array_equal(found.group, idx % 4)  # sphere k was painted colour k % 4


def test_spheres_lit_from_one_side():
    """White spheres under a lab's light from above: the side away from it is darker (0.6 of
    the lit side), and the boundary is unmixed against the colours next to it, so the centres do
    not move towards the light."""
    rng = np.random.default_rng(5)
    cam = _camera()
    spheres = _grid_spheres(cam, rng, depth=(1.5, 3.0), colours=((245, 245, 245),))
    img = render_spheres(cam, spheres, background=(35, 35, 40), noise=1.5, seed=5, light=[0.3, -0.4, 0.87])
    truth = cam.project(np.array([S for S, _, _ in spheres]))
    found = detect_blobs(img, ["white"], camera=cam)
    assert len(found) == 40
    err, idx = _nearest_error(found.centres, truth)
    assert sorted(idx) == list(range(40))
    bias = (found.centres - truth[idx]).mean(axis=0)
    # px, spheres of 3-4 px radius (measured 0.06 and 0.14; unmixed against one colour for the
    # whole blob, the centres move 0.37 px towards the light)
    assert np.linalg.norm(bias) < 0.1 and err.max() < 0.25


def test_bright_spheres_on_a_dark_grey_image():
    """Retro-reflective markers under ring lights: bright discs on a near-black grey image."""
    rng = np.random.default_rng(3)
    cam = _camera()
    spheres = _grid_spheres(cam, rng, depth=(2.0, 4.0), colours=((250, 250, 250),))
    img = render_spheres(cam, spheres, background=(15, 15, 15), noise=2.0, seed=3, shading=0.1)[..., 0]
    truth = cam.project(np.array([S for S, _, _ in spheres]))
    found = detect_blobs(img, ["bright"], camera=cam)
    assert len(found) == 40
    err, _ = _nearest_error(found.centres, truth)
    assert err.max() < 0.06                             # px; 2-4 px radius discs


def test_merged_blobs_are_split_or_rejected():
    """Two spheres touching or overlapping in the image (one in front of the other)."""
    K = np.array([[900.0, 0, 320], [0, 900, 240], [0, 0, 1]])
    cam = Camera.look_at("cam", (640, 480), K, [0.0, -3.0, 1.0], [0.0, 0.0, 1.0])
    rng = np.random.default_rng(4)
    n_split = n_rejected = 0
    for trial in range(30):
        r1, r2 = rng.uniform(0.010, 0.015, 2)
        S1 = _on_ray(cam, np.array([320.0, 240.0]) + rng.uniform(-5, 5, 2), 3.0)
        ang = rng.uniform(0, 2 * np.pi)
        S2 = S1 + rng.uniform(0.5, 1.0) * (r1 + r2) * np.array([np.cos(ang), 0, np.sin(ang)])
        S2 = S2 + [0.0, rng.uniform(-0.1, 0.1), 0.0]    # one a little behind the other
        img = render_spheres(cam, [(S1, r1, (230,) * 3), (S2, r2, (230,) * 3)], noise=1.5, seed=trial)
        truth = cam.project(np.array([S1, S2]))
        found = detect_blobs(img, ["white"], camera=cam)
        assert len(found) in (0, 2)                     # never one centre for two spheres
        if len(found) == 2:
            err, idx = _nearest_error(found.centres, truth)
            assert sorted(idx) == [0, 1]
            assert err.max() < 0.5                      # px (measured up to 0.4 on 3-5 px discs)
            n_split += found.split.all()
        else:
            assert found.n_rejected == 1
            n_rejected += 1
        rejected = detect_blobs(img, ["white"], camera=cam, split=False)
        assert len(rejected) in (0, 2) and rejected.split.sum() == 0
    assert n_split >= 20 and n_rejected <= 5            # measured: 26 split, 3 rejected


def test_blob_table_stacks_frames_in_order():
    b0 = Blobs(np.array([[1.0, 2.0], [3.0, 4.0]]), np.ones(2), np.ones(2), np.array([0, 1]),
               np.zeros(2, bool), ("white", "red"))
    b1 = Blobs(np.zeros((0, 2)), np.ones(0), np.ones(0), np.zeros(0, np.int64), np.zeros(0, bool),
               ("white", "red"))
    b2 = Blobs(np.array([[5.0, 6.0]]), np.ones(1), np.ones(1), np.array([1]), np.zeros(1, bool),
               ("white", "red"))
    table = BlobTable.from_frames([b0, b1, b2])
    assert table.n_frames == 3 and len(table) == 3
    np.testing.assert_array_equal(table.frame, [0, 0, 2])
    np.testing.assert_array_equal(table.group, [0, 1, 1])
    np.testing.assert_array_equal(table.frame_slices(), [0, 2, 2, 3])
    unsorted = BlobTable(np.array([2, 0, 1]), np.array([[1.0, 1], [2, 2], [np.nan, 3]]))
    np.testing.assert_array_equal(unsorted.frame, [0, 2])       # sorted; the NaN row dropped
    np.testing.assert_array_equal(unsorted.centres, [[2.0, 2], [1, 1]])
    with pytest.raises(BlobError, match="colour groups"):
        BlobTable.from_frames([b0, Blobs(np.zeros((0, 2)), np.ones(0), np.ones(0), np.zeros(0, np.int64),
                                         np.zeros(0, bool), ("white",))])


def test_bad_input():
    with pytest.raises(BlobError, match="Unknown colour group 'mauve'"):
        detect_blobs(np.zeros((10, 10, 3), np.uint8), ["mauve"])
    with pytest.raises(BlobError, match=r"\(H, W, 3\)"):
        detect_blobs(np.zeros((10, 10, 4), np.uint8))
    with pytest.raises(BlobError, match="group indices"):
        BlobTable(np.array([0]), np.array([[1.0, 2.0]]), group=np.array([2]), groups=("white",))
    with pytest.raises(BlobError, match="one area per centre"):
        correct_sphere_centres(_camera(), np.zeros((2, 2)), np.ones(3))


def test_trial_detection_progress_is_plain_lines_off_a_terminal(tmp_path, capsys):
    # two cameras of three frames (a white disc on grey): the progress goes to stderr as one
    # plain line, no carriage-return bar (a log or a pipe records every redraw)
    import cv2

    from capture.blobs import detect_trial_blobs

    for cam in ("cam_0", "cam_1"):
        (tmp_path / cam).mkdir()
        for k in range(3):
            img = np.full((120, 160, 3), 60, np.uint8)
            cv2.circle(img, (50 + 10 * k, 60), 9, (240, 240, 240), -1, cv2.LINE_AA)
            cv2.imwrite(str(tmp_path / cam / f"{k:06d}.png"), img)
    tables = detect_trial_blobs({c: tmp_path / c for c in ("cam_0", "cam_1")}, ("white",), n_workers=1,
                                progress=True)
    assert [len(t) for t in tables] == [3, 3]
    err = capsys.readouterr().err
    assert "\r" not in err
    assert err.startswith("detecting spheres: 2 cameras in ") and err.count("\n") == 1
