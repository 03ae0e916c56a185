"""The lab frame's covariance from its floor views, against repeated noisy fits."""

import tomllib

import numpy as np
import pytest
import tomli_w
from scipy.spatial.transform import Rotation

from calibration.camera import Camera, CameraError
from calibration.lab_frame import (
    lab_frame_covariance,
    lab_point_covariance,
    with_lab_frame_covariance,
)
from calibration.rig import CameraRig, RigFileError
from calibration.rig_calibration import T_BOARD_LAB, lab_frame_from_detections
from capture.triangulation import triangulate

K = [[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]]


def _rig():
    """Four cameras 3 m around a 1.2 x 0.84 m floor board, 2 m up."""
    cams = []
    for k, a in enumerate(np.radians([20, 110, 200, 290])):
        eye = [0.6 + 3 * np.cos(a), 0.42 + 3 * np.sin(a), 2.0]
        cams.append(Camera.look_at(f"cam_{k}", (1280, 720), K, eye, [0.6, 0.42, 0.0],
                                   distortion=[-0.1, 0.02, 0, 0, 0]))
    return CameraRig(cams)


def _floor():
    """The floor board's inner corners in its own frame and in the lab frame."""
    gx, gy = np.meshgrid(np.arange(1, 10) * 0.12, np.arange(1, 7) * 0.12)
    board = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)]
    T_lab_board = np.linalg.inv(T_BOARD_LAB)
    return board, board @ T_lab_board[:3, :3].T + T_lab_board[:3, 3]


def test_the_covariance_predicts_the_scatter_of_repeated_lab_frames():
    """400 floor stills with 0.15 px of corner noise: each lab frame found by
    lab_frame_from_detections (scipy's least squares, the cameras fixed) against the truth; the
    errors' Mahalanobis distances under the covariance of each fit follow chi-square(6)."""
    rig = _rig()
    board, lab = _floor()
    exact = np.stack([c.project(lab) for c in rig])
    rng = np.random.default_rng(0)
    d2, errors, sd = [], [], []
    for _ in range(400):
        img = exact + rng.normal(0, 0.15, exact.shape)
        found = lab_frame_from_detections(rig, img, board)
        cov = found[0].lab_frame_covariance
        assert all(np.array_equal(c.lab_frame_covariance, cov) for c in found)
        # the estimated frame's pose in the true one, from a camera's two poses
        T = np.linalg.inv(np.asarray(rig[0].T_cam_lab)) @ np.asarray(found[0].T_cam_lab)
        e = np.r_[Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]]
        errors.append(e)
        sd.append(np.sqrt(np.diag(cov)))
        d2.append(e @ np.linalg.solve(cov, e))
    d2 = np.array(d2)
    # chi-square(6): mean 6, and its 95th percentile 12.6
    assert np.mean(d2) == pytest.approx(6.0, rel=0.12)
    assert np.mean(d2 > 12.59) == pytest.approx(0.05, abs=0.03)
    # each parameter's spread against its predicted sd, within 10 %
    np.testing.assert_allclose(np.std(errors, axis=0) / np.mean(sd, axis=0), 1.0, atol=0.1)


def test_a_point_inherits_the_frame_s_uncertainty_by_its_distance():
    rng = np.random.default_rng(1)
    A = rng.normal(size=(6, 6))
    S = A @ A.T * 1e-6
    X = np.array([[0.5, -1.0, 1.2], [0.0, 0.0, 0.0]])
    draws = rng.multivariate_normal(np.zeros(6), S, 200_000)
    moved = X[None] + np.cross(draws[:, None, :3], X[None]) + draws[:, None, 3:]
    for k in range(2):
        np.testing.assert_allclose(lab_point_covariance(X, S)[k], np.cov(moved[:, k].T),
                                   atol=0.02 * np.abs(S).max())
    np.testing.assert_allclose(lab_point_covariance(X[1], S), S[3:, 3:])   # at the origin: tau
    assert np.isnan(lab_point_covariance([np.nan, 0, 0], S)).any()


def test_triangulate_adds_the_lab_frame_to_the_covariance_only():
    rig = _rig()
    board, lab = _floor()
    rng = np.random.default_rng(2)
    found = lab_frame_from_detections(rig, np.stack([c.project(lab) for c in rig])
                                      + rng.normal(0, 0.2, (4, len(lab), 2)), board)
    X = rng.uniform([-0.5, -0.5, 0.0], [1.5, 1.5, 1.5], (200, 3))
    obs = np.stack([c.project(X) for c in found]) + rng.normal(0, 0.2, (4, 200, 2))
    with_lab = triangulate(found, obs, pixel_noise=0.2)
    without = triangulate(found, obs, pixel_noise=0.2, lab_frame=False)
    np.testing.assert_array_equal(with_lab.points, without.points)
    assert without.lab_frame_covariance is None
    np.testing.assert_allclose(with_lab.lab_frame_covariance,
                               lab_point_covariance(with_lab.points, found[0].lab_frame_covariance))
    np.testing.assert_allclose(with_lab.covariance, without.covariance + with_lab.lab_frame_covariance)
    # a rig of cameras without it (another tool's file) is as before
    bare = CameraRig([c.replace(lab_frame_covariance=None) for c in found])
    assert triangulate(bare, obs, pixel_noise=0.2).lab_frame_covariance is None


def test_saved_with_the_cameras_in_the_file_s_units(tmp_path):
    S = np.diag([1e-8, 2e-8, 3e-8, 1e-8, 4e-8, 9e-8])
    S[0, 3] = S[3, 0] = 5e-9
    rig = with_lab_frame_covariance(_rig(), S)
    path = rig.save(tmp_path / "calibration.toml")
    back = CameraRig.load(path)
    assert back == rig
    np.testing.assert_array_equal(back[2].lab_frame_covariance, S)
    doc = tomllib.loads(path.read_text())
    doc["metadata"]["units"] = "mm"
    for name in doc:
        if name != "metadata":
            doc[name]["translation"] = [1000 * t for t in doc[name]["translation"]]
            cov = np.array(doc[name]["lab_frame_covariance"])
            cov[3:] *= 1000
            cov[:, 3:] *= 1000
            doc[name]["lab_frame_covariance"] = cov.tolist()
    (tmp_path / "mm.toml").write_text(tomli_w.dumps(doc))
    np.testing.assert_allclose(CameraRig.load(tmp_path / "mm.toml")[0].lab_frame_covariance, S,
                               rtol=1e-12, atol=0)
    doc = tomllib.loads(path.read_text())
    doc["cam_01"]["lab_frame_covariance"] = [[0.0] * 5] * 6
    (tmp_path / "bad.toml").write_text(tomli_w.dumps(doc))
    with pytest.raises(RigFileError, match=r"\[cam_01\].*lab_frame_covariance"):
        CameraRig.load(tmp_path / "bad.toml")
    with pytest.raises(CameraError, match="non-negative diagonal"):
        rig[0].replace(lab_frame_covariance=-S)


def test_too_few_corners_give_no_covariance():
    rig = _rig()
    _, lab = _floor()
    img = np.full((4, len(lab), 2), np.nan)
    img[0, :3] = rig[0].project(lab[:3])
    assert lab_frame_covariance(rig, img, lab) is None
