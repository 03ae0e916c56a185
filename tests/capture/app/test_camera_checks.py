"""Per-camera checks of a tracked trial, on detections and view errors made here with known
counts and RMS."""

import numpy as np
import pytest

from capture.app.camera_checks import FEW_SHARE, check_cameras, lost_by

CAMS = ["cam_00", "cam_01", "cam_02", "cam_03"]


def _trial(seed=0, n_frames=30, n_points=40, sigma=(0.05, 0.05, 0.05, 0.05)):
    """Every camera sees 80 % of the points; each view used with Gaussian pixel errors of
    `sigma` px per coordinate (2-D RMS sigma * sqrt(2))."""
    rng = np.random.default_rng(seed)
    detected = rng.random((4, n_frames, n_points)) < 0.8
    err = np.where(detected, np.hypot(*rng.normal(0, 1, (2, 4, n_frames, n_points)))
                   * np.asarray(sigma)[:, None, None], np.nan)
    return detected, err


def test_normal_cameras_are_not_flagged():
    detected, err = _trial()
    checks = check_cameras(CAMS, detected, err, trial="walking",
                           calibration_rms_px={c: 0.03 for c in CAMS})
    assert [c.flags for c in checks] == [()] * 4 and all(c.message == "" for c in checks)
    for k, c in enumerate(checks):
        assert c.detections == detected[k].sum() == c.observations
        # 2-D RMS of sigma-per-coordinate errors is sigma * sqrt(2), within 5 % over ~960 views
        assert c.rms_px == pytest.approx(0.05 * np.sqrt(2), rel=0.05)
        assert c.reference == "calibration" and c.reference_rms_px == 0.03


def test_a_blank_camera_and_the_one_it_leaves_alone():
    detected, err = _trial()
    detected[2] = False
    err[2] = np.nan
    err[0, :, :30] = np.nan   # cam_00's views of 30 of the 40 points lost their partner
    checks = {c.camera: c for c in check_cameras(CAMS, detected, err, trial="walking")}
    assert checks["cam_02"].flags == ("no detections",)
    assert "trial 'walking': camera 'cam_02': detected no marker in 30 frames" in checks["cam_02"].message
    share = checks["cam_00"].observations / checks["cam_00"].detections
    assert share < FEW_SHARE and checks["cam_00"].flags == ("few observations",)
    assert f"{checks['cam_00'].observations} of its {checks['cam_00'].detections} detections" \
        in checks["cam_00"].message
    assert "the camera(s) sharing its view of them saw little (cam_02)" in checks["cam_00"].message
    assert checks["cam_01"].flags == checks["cam_03"].flags == ()


def test_few_detections():
    detected, err = _trial()
    keep = np.zeros_like(detected[1])
    keep[:3] = True                   # 3 of 30 frames: 10 % of the others
    detected[1] &= keep
    err[1][~detected[1]] = np.nan
    c = check_cameras(CAMS, detected, err, trial="static")[1]
    assert c.flags == ("few detections",) and "% of the other cameras' median" in c.message


def test_high_reprojection_rms_against_calibration_or_the_others():
    detected, err = _trial(sigma=(0.05, 0.05, 3.0, 0.05))
    checks = check_cameras(CAMS, detected, err, trial="walking", calibration_rms_px={"cam_02": 0.3})
    c = checks[2]
    assert c.flags == ("high reprojection RMS",) and c.reference == "calibration"
    assert c.rms_px == pytest.approx(3.0 * np.sqrt(2), rel=0.05)
    assert f"reprojection RMS {c.rms_px:.2f} px" in c.message and "its calibration (0.30 px)" in c.message
    assert [x.flags for k, x in enumerate(checks) if k != 2] == [()] * 3  # its partners are cleared
    assert "while cam_00-cam_01 " in c.message
    # without a calibration RMS, the best-agreeing pair is the reference: 0.05 * sqrt(2) px
    c = check_cameras(CAMS, detected, err, trial="walking")[2]
    assert c.reference == "best pair" and c.reference_rms_px == pytest.approx(0.05 * np.sqrt(2), rel=0.1)
    assert "the best-agreeing pair" in c.message
    # a small RMS is never flagged, however many times its reference
    detected, err = _trial(sigma=(0.05, 0.05, 0.3, 0.05))
    assert check_cameras(CAMS, detected, err, trial="walking")[2].flags == ()


def test_blame_goes_to_the_camera_common_to_the_pairs_that_disagree():
    """Points seen by two cameras only (pairs 0-2, 1-2, 1-3): a shifted cam_02 puts its two pairs
    off, and both of its views' errors up, cam_00's (paired with cam_02 only) as much as its own."""
    n = 600
    err = np.full((4, 1, 3 * n), np.nan)
    rng = np.random.default_rng(1)
    for a, b, s, cols in ((0, 2, 1.0, slice(0, n)), (1, 2, 0.7, slice(n, 2 * n)), (1, 3, 0.06, slice(2 * n, 3 * n))):
        err[a, 0, cols] = np.abs(rng.normal(0, s, n))
        err[b, 0, cols] = np.abs(rng.normal(0, s, n))
    detected = np.isfinite(err)
    checks = check_cameras(CAMS, detected, err, trial="walking", calibration_rms_px={c: 0.03 for c in CAMS})
    assert [c.flags for c in checks] == [(), (), ("high reprojection RMS",), ()]
    assert checks[0].rms_px > checks[2].rms_px       # the partner's own RMS is the highest
    assert "with cam_00 1.0" in checks[2].message and "cam_01 0.7" in checks[2].message
    # two cameras that see only each other and disagree: both named
    only = np.full((2, 1, n), np.nan)
    only[:, 0] = np.abs(rng.normal(0, 1.0, (2, n)))
    pair = check_cameras(CAMS[:2], np.isfinite(only), only, trial="t", calibration_rms_px={c: 0.03 for c in CAMS})
    assert [c.flags for c in pair] == [("high reprojection RMS",)] * 2


def test_a_blamed_camera_whose_own_views_fit_is_named_by_its_pairs():
    """Weighted heavily, a camera's own views can fit better than its calibration while its
    pair disagrees: the message quotes the pair, not a misleading "0.1 x its calibration"."""
    n = 600
    rng = np.random.default_rng(3)
    err = np.full((2, 1, n), np.nan)
    err[0, 0] = np.abs(rng.normal(0, 0.01, n))            # the points sit on cam_00's rays
    err[1, 0] = np.abs(rng.normal(0, 1.3, n))
    checks = check_cameras(CAMS[:2], np.isfinite(err), err, trial="t",
                           calibration_rms_px={CAMS[0]: 0.2, CAMS[1]: 0.2})
    first = checks[0]
    assert first.flags == ("high reprojection RMS",)
    assert "x its calibration" not in first.message
    assert f"with {CAMS[1]} " in first.message and "against 0.20 px in its calibration" in first.message
    assert "its own views fit at 0.01 px" in first.message


def test_lost_by_names_who_detected_what():
    detected = np.zeros((4, 5, 3), bool)
    detected[1, :, 0] = True
    detected[3, :2, 0] = True
    assert lost_by(CAMS, detected, ["RMFE", "RMMA", "X"], ["RMFE", "RMMA", "NONE"]) == {
        "RMFE": {"cam_01": 5, "cam_03": 2}, "RMMA": {}, "NONE": {}}


def test_shapes_are_checked():
    with pytest.raises(ValueError, match=r"Expected `detected` of shape \(4, n_frames, n_points\)"):
        check_cameras(CAMS, np.zeros((3, 2, 2), bool), np.zeros((3, 2, 2)), trial="t")


def test_explain_missing_names_who_detected_the_markers_and_the_cause(tmp_path):
    """What the static trial's kinematics step adds to its missing-markers error, from the files
    track_trial writes (tracking.npz: detected, labels, cameras; summary.json: the checks)."""
    import json

    from capture.app.camera_checks import explain_missing

    labels = ["RMFE", "RMMA", "LASI", "RASI"]
    detected = np.zeros((4, 3, 4), bool)
    detected[1, :, :2] = True                 # RMFE, RMMA: cam_01 only
    detected[[1, 3], :, 3] = True             # RASI: two cameras
    np.savez(tmp_path / "tracking.npz", detected=detected, labels=np.array(labels), cameras=np.array(CAMS))
    checks = check_cameras(CAMS, detected, np.where(detected, 0.1, np.nan), trial="static")
    (tmp_path / "summary.json").write_text(json.dumps({"markers": {"cameras": {c.camera: c.as_json()
                                                                               for c in checks}}}))
    text = explain_missing(tmp_path, ["RMFE", "RMMA", "LASI"])
    assert text.startswith("RMFE, RMMA were detected by cam_01 only (a marker needs two cameras); LASI was "
                           "detected by no camera"), text
    assert "the likely cause: camera 'cam_00' (no detections in this trial); camera 'cam_02' (no detections" \
        in text
    assert explain_missing(tmp_path / "nothing", ["RMFE"]) == ""
