"""Tests of calibration.bundle: pose graph and bundle adjustment on synthetic board detections.

The detections are made by projecting the board's points through known cameras
(calibration.simulation: Camera.project plus Gaussian pixel noise); the adjusted rig is
compared with the truth.
"""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from calibration.bundle import (
    BundleError,
    WandObservations,
    average_rotations,
    board_image_points,
    bundle_adjust,
    triangulate_linear,
)
from calibration.camera import Camera
from calibration.simulation import board_views, grid_points, ring_of_cameras, unposed_guess

NOISE_PX = 0.2          # per-coordinate standard deviation of the injected pixel noise


# ---------------------------------------------------------------------------- synthetic rig
def in_true_lab(cam_rig, true_cam0):
    """An adjusted camera (rig frame = camera 0's frame) expressed in the true lab frame."""
    return Camera.from_T_cam_lab(cam_rig.name, cam_rig.size, cam_rig.matrix, cam_rig.distortion,
                                 cam_rig.T_cam_lab @ true_cam0.T_cam_lab)


def rotation_error_deg(a, b):
    return np.rad2deg(Rotation.from_matrix(a.rotation_matrix @ b.rotation_matrix.T).magnitude())


DESYNC_SHIFT_PX = (5.0, -4.0)


@pytest.fixture(scope="module")
def rig_case():
    """Four cameras, 80 board views, three views displaced as by a late shutter, one adjustment."""
    rng = np.random.default_rng(7)
    cams = ring_of_cameras(rng)
    obj = grid_points()
    img, T = board_views(cams, obj, 80, rng, noise=NOISE_PX)
    seen = np.isfinite(img[..., 0]).sum(axis=-1) >= 20                 # well-seen views
    multi = np.flatnonzero(seen.sum(axis=0) >= 3)
    desync = {(int(np.flatnonzero(seen[:, f])[k % 3]), int(f)) for k, f in enumerate(multi[:3])}
    for c, f in desync:
        img[c, f] += DESYNC_SHIFT_PX
    init = [unposed_guess(c) for c in cams]
    result = bundle_adjust(init, img, obj)
    return cams, obj, img, T, init, desync, result


def test_adjusted_rig_matches_truth(rig_case):
    cams, _, _, _, init, _, result = rig_case
    for est, true, start in zip(result.cameras, cams, init):
        lab = in_true_lab(est, cams[0])
        # 2 mm / 0.1 degree: the acceptance figures of a mocap calibration
        assert np.linalg.norm(lab.center - true.center) < 2e-3, est.name
        assert rotation_error_deg(lab, true) < 0.1, est.name
        # the principal point started 2-3.2 px off; ~35 views of a 0.5 m board at 0.2 px noise
        # pin it to about 1 px (its standard error), so 1.5 px bounds a converged refinement
        assert np.abs(est.matrix[:2, 2] - true.matrix[:2, 2]).max() < 1.5, est.name
        assert np.abs(start.matrix[:2, 2] - true.matrix[:2, 2]).max() > 2.0
        # focal started 1 % (9 px) off: refined to 0.1 %
        np.testing.assert_allclose(np.diag(est.matrix)[:2], np.diag(true.matrix)[:2], rtol=1e-3)
    pp_err = [np.abs(e.matrix[:2, 2] - t.matrix[:2, 2]) for e, t in zip(result.cameras, cams)]
    pp_start = [np.abs(s.matrix[:2, 2] - t.matrix[:2, 2]) for s, t in zip(init, cams)]
    assert np.mean(pp_err) < 0.4 * np.mean(pp_start)


def test_reprojection_rms_is_the_injected_noise(rig_case):
    *_, result = rig_case
    # RMS of the 2-D error; for Gaussian noise of sigma per coordinate it is sigma * sqrt(2),
    # slightly less after fitting (the parameters absorb a little of the noise): within 10 %
    np.testing.assert_allclose(result.rms_px, NOISE_PX * np.sqrt(2), rtol=0.10)


def test_desynchronised_views_are_found_and_left_out(rig_case):
    cams, _, _, _, _, desync, result = rig_case
    found = set(result.desynchronised)
    injected = {(cams[c].name, f) for c, f in desync}
    # every displaced view is found, in no other frame; a good view of the same frame may go
    # with it when the leave-one-out test cannot single the displaced one out
    assert injected <= found
    assert {f for _, f in found} == {f for _, f in injected}
    for c, f in desync:
        assert np.isnan(result.view_rms_px[c, f])
        # the displaced view still fits well on its own
        assert result.pnp_rms_px[c, f] < 1.0



@pytest.fixture(scope="module")
def subtle_case():
    """The rig of `rig_case` without its 5 px shifts; instead three views catch the board turned
    0.4 degrees about its normal (a board caught turning a moment later), moving its corners
    by 0.2-0.6 px: under the RMS test's 1 px floor."""
    rng = np.random.default_rng(7)
    cams = ring_of_cameras(rng)
    obj = grid_points()
    img, T = board_views(cams, obj, 48, rng, noise=NOISE_PX)
    seen = np.isfinite(img[..., 0]).sum(axis=-1) >= 20
    multi = np.flatnonzero(seen.sum(axis=0) >= 3)
    turned = {(int(np.flatnonzero(seen[:, f])[k % 3]), int(f)) for k, f in enumerate(multi[:3])}
    clean = img.copy()
    turn = Rotation.from_rotvec([0, 0, np.deg2rad(0.4)]).as_matrix()
    centre = obj.mean(axis=0)
    for c, f in turned:
        X = (obj - centre) @ turn.T + centre
        X = X @ T[f, :3, :3].T + T[f, :3, 3]
        px = cams[c].project(X) + rng.normal(0, NOISE_PX, (len(obj), 2))
        img[c, f] = np.where(np.isfinite(img[c, f]), px, np.nan)
    init = [unposed_guess(c) for c in cams]
    return cams, obj, clean, img, init, turned


def test_consistency_test_finds_views_of_a_turned_board(subtle_case):
    cams, obj, _, img, init, shifted = subtle_case
    plain = bundle_adjust(init, img, obj)
    tested = bundle_adjust(init, img, obj, consistency_alpha=0.01)
    injected = {(cams[c].name, f) for c, f in shifted}
    assert not injected & set(plain.desynchronised)           # under the RMS test's floor
    assert injected <= set(tested.desynchronised)
    # nothing else (a frame of two views would lose both; these frames have three or more)
    assert set(tested.desynchronised) == injected
    for c, f in shifted:
        assert np.isnan(tested.view_rms_px[c, f])


def test_consistency_test_leaves_consistent_views_alone(subtle_case):
    """On views with Gaussian noise only, the Bonferroni bound (1 % for the whole rig) finds
    none, so the adjustment is the plain one."""
    cams, obj, clean, _, init, _ = subtle_case
    from calibration.bundle import fit_board_poses, inconsistent_views, intrinsic_vector

    ext = np.stack([np.r_[c.rotation, c.translation] for c in cams])
    intr = np.stack([intrinsic_vector(c) for c in cams])
    obj_c = obj - obj.mean(axis=0)
    use = np.isfinite(clean[..., 0]).sum(axis=-1) >= 4
    boards = np.zeros((clean.shape[1], 6))
    result = bundle_adjust(init, clean, obj, consistency_alpha=0.01)
    assert result.desynchronised == bundle_adjust(init, clean, obj).desynchronised == ()
    # against the true cameras and poses, the offset scale fitted to the views is ~0 and no
    # view fails
    boards = fit_board_poses(ext, intr, obj_c, clean, use, boards + [0, 0, 0, 0, 0, 1.0],
                             use.sum(axis=0) >= 1, iterations=12)
    bad, s_px = inconsistent_views(ext, intr, obj_c, clean, use, boards, NOISE_PX)
    assert not bad.any()
    assert s_px < 0.05                                          # pixels, against 0.2 of noise


def test_board_poses_match_truth(rig_case):
    cams, obj, _, T, _, _, result = rig_case
    T_lab_board = np.linalg.inv(cams[0].T_cam_lab) @ result.T_rig_board
    used = np.isfinite(result.T_rig_board[:, 0, 0])
    assert used.sum() > 60
    err = np.linalg.norm(T_lab_board[used, :3, 3] - T[used, :3, 3], axis=-1)
    assert np.median(err) < 2e-3          # 2 mm, as the cameras (the gauge is camera 0's pose)
    corners = np.einsum("fij,pj->fpi", T_lab_board[used, :3, :3], obj) + T_lab_board[used, None, :3, 3]
    spacing = np.linalg.norm(np.diff(corners, axis=1)[:, :9], axis=-1)   # along a row of 10
    np.testing.assert_allclose(spacing.mean(), 0.05, atol=1e-4)          # the board's 50 mm


def test_camera_sharing_no_view_fails_naming_it():
    rng = np.random.default_rng(3)
    cams = ring_of_cameras(rng)
    obj = grid_points()
    img, _ = board_views(cams, obj, 30, rng, noise=NOISE_PX)
    others = np.isfinite(img[:3, :, 0, 0]).any(axis=0)
    img[3, others] = np.nan                 # cam3 sees the board only when no other camera does
    assert np.isfinite(img[3]).any()
    with pytest.raises(BundleError, match="Camera 'cam3' shares no board view"):
        bundle_adjust([unposed_guess(c) for c in cams], img, obj)


def test_camera_seeing_nothing_fails_naming_it():
    rng = np.random.default_rng(4)
    cams = ring_of_cameras(rng, n_cams=3)
    obj = grid_points()
    img, _ = board_views(cams, obj, 20, rng, noise=NOISE_PX)
    img[1] = np.nan
    with pytest.raises(BundleError, match="Camera 'cam1' has no usable board view"):
        bundle_adjust(cams, img, obj)


def test_wand_length_is_reported_and_held():
    rng = np.random.default_rng(11)
    cams = ring_of_cameras(rng, n_cams=3)
    obj = grid_points()
    img, _ = board_views(cams, obj, 40, rng, noise=NOISE_PX)
    n = 60
    a = np.array([0, 0, 0.8]) + rng.uniform(-0.5, 0.5, (n, 3))
    direction = rng.normal(size=(n, 3))
    b = a + 0.5 * direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    ends = np.stack([a, b], axis=1)                                         # (n, 2, 3)
    wand_px = np.stack([c.project(ends) for c in cams]) + rng.normal(0, NOISE_PX, (3, n, 2, 2))
    result = bundle_adjust([unposed_guess(c) for c in cams], img, obj,
                           wand=WandObservations(wand_px, 0.5))
    lengths = result.wand_lengths
    assert np.isfinite(lengths).all()
    # 0.2 px noise at 1.5 m with f = 900 px: about 0.3 mm per end; mean within 0.3 mm of 500 mm
    assert abs(lengths.mean() - 0.5) < 3e-4
    assert lengths.std() < 1e-3


def test_board_image_points_from_detections():
    class Det:
        def __init__(self, ids, pts):
            self.ids, self.image_points = np.array(ids), np.array(pts, float)

    dense = board_image_points([Det([2, 0], [[1, 2], [3, 4]]), None], n_points=3)
    assert dense.shape == (2, 3, 2)
    np.testing.assert_array_equal(dense[0, 2], [1, 2])
    np.testing.assert_array_equal(dense[0, 0], [3, 4])
    assert np.isnan(dense[0, 1]).all() and np.isnan(dense[1]).all()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), outliers=st.integers(0, 3))
def test_average_rotations_is_robust(seed, outliers):
    rng = np.random.default_rng(seed)
    centre = Rotation.random(random_state=rng)
    small = Rotation.from_rotvec(rng.normal(0, 0.01, (12, 3)))
    R = (centre * small).as_matrix()
    R[:outliers] = Rotation.random(outliers, random_state=rng).as_matrix() if outliers else R[:0]
    mean = average_rotations(R)
    # 9-12 inliers with 0.01 rad per axis (0.017 rad in norm); up to 3 arbitrary outliers move
    # the geodesic median by about one inlier spread, where a plain mean would move by ~1 rad
    assert (Rotation.from_matrix(mean) * centre.inv()).magnitude() < 0.02


def test_triangulate_linear_round_trip():
    rng = np.random.default_rng(5)
    cams = ring_of_cameras(rng, n_cams=3)
    p = np.array([0, 0, 0.8]) + rng.uniform(-0.4, 0.4, (7, 5, 3))
    px = np.stack([c.project(p) for c in cams])
    px[2, 0] = np.nan                       # seen by two cameras: still triangulated
    px[1:, 1] = np.nan                      # seen by one camera: NaN
    out = triangulate_linear(cams, px)
    assert out.shape == (7, 5, 3)
    np.testing.assert_allclose(out[[0, *range(2, 7)]], p[[0, *range(2, 7)]], atol=1e-9)
    assert np.isnan(out[1]).all()



@pytest.mark.parametrize("case", ["shared", "independent"])
def test_noise_estimate_separates_view_offsets_from_noisy_views(case):
    """The noise the intrinsics prior is weighed against counts an error shared by a view's
    points (the whole board displaced) once per point, and a view with large but independent
    residuals (corners seen at a slant) not at all."""
    rng = np.random.default_rng(1)
    cams = ring_of_cameras(rng)
    obj = grid_points()
    img, _ = board_views(cams, obj, 40, rng, noise=NOISE_PX)
    n_per_view = np.isfinite(img[..., 0]).sum() / np.isfinite(img[..., 0]).any(axis=-1).sum()
    if case == "shared":
        shared = 0.3                                     # px per coordinate, one per view
        img += rng.normal(0, shared, img.shape[:2] + (1, 2))
        expected = np.sqrt(NOISE_PX ** 2 + n_per_view * shared ** 2)       # ~2.5 px
    else:
        noisy = rng.random(img.shape[:2]) < 0.15          # views of 4x noisier corners
        img += np.where(noisy[..., None, None], rng.normal(0, 4 * NOISE_PX, img.shape), 0.0)
        expected = NOISE_PX
    # the true intrinsics, unposed: no model error, the noise estimate alone is tested
    start = [dataclasses.replace(c, rotation=np.zeros(3), translation=np.zeros(3)) for c in cams]
    result = bundle_adjust(start, img, obj, find_desynchronised=False)
    # the board poses and cameras absorb all but ~15 of the 130 offset coordinates: an estimate
    # of the shared variance from those has a standard error of ~35 % (18 % in the scale)
    assert expected / 1.3 < result.noise_px < expected * 1.3


def test_still_frames_are_never_left_out_as_desynchronised(rig_case):
    """A still (a floor board's view per camera) has no instant to be caught at: a view of it
    displaced as the desynchronised ones are stays in the adjustment when the frame is named
    in `still_frames`, while the moving board's displaced views are still found."""
    cams, obj, img, _, init, desync, _ = rig_case
    seen = np.isfinite(img[..., 0]).sum(axis=-1) >= 20
    frames = [f for f in np.flatnonzero(seen.sum(axis=0) >= 3) if f not in {f for _, f in desync}]
    still = int(frames[0])
    cam = int(np.flatnonzero(seen[:, still])[0])
    shifted = img.copy()
    shifted[cam, still] += DESYNC_SHIFT_PX
    result = bundle_adjust(init, shifted, obj, still_frames=[still])
    frames_out = {f for _, f in result.desynchronised}
    assert still not in frames_out and np.isfinite(result.view_rms_px[cam, still])
    assert {(cams[c].name, f) for c, f in desync} <= set(result.desynchronised)
