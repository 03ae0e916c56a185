"""Unsynchronised cameras, calibration bursts, per-camera defocus and JPEG compression in
rendered sessions: what each option changes in the images, and that the truth stays put."""

import hashlib
import tomllib

import cv2
import numpy as np
import pytest

from capture.app.session import load_session
from synthetic_images.session import SessionError, SessionSpec, make_session

RATE = 50.0
TINY = dict(cameras=2, size=(320, 180), frames=3, static_frames=1, calibration_frames=4,
            calibration_burst=2, noise=0.0, images=True, processes=1)


def _digest(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """The same tiny session in step, and with cam_01 exposing one frame interval late."""
    root = tmp_path_factory.mktemp("timing")
    return (make_session(root / "sync", **TINY),
            make_session(root / "late", time_offsets={"cam_01": 1.0 / RATE}, **TINY))


def test_offsets_shift_the_exposures_and_leave_the_truth(pair):
    """Without noise, cam_01's frame k one frame interval late is its in-step frame k + 1
    (the same instant), in the trials and within each calibration burst; cam_00 and every
    truth file are unchanged."""
    sync, late = pair
    a, b = _digest(sync), _digest(late)
    for key in a:
        if key.startswith("truth/") or "cam_00" in key or key.startswith("floor/"):
            assert a[key] == b[key], key
    for k in range(2):
        assert b[f"trials/walking/cam_01/{k:06d}.png"] == a[f"trials/walking/cam_01/{k + 1:06d}.png"]
    for burst in range(2):                       # frames (burst, 0) late = (burst, 1) in step
        assert b[f"calibration/cam_01/{2 * burst:06d}.png"] == a[f"calibration/cam_01/{2 * burst + 1:06d}.png"]
    assert b["trials/walking/cam_01/000000.png"] != a["trials/walking/cam_01/000000.png"]
    doc = tomllib.loads((late / "session.toml").read_text())
    assert doc["synthetic"]["time_offsets"] == {"cam_01": pytest.approx(0.02)}
    assert "time_offsets" not in doc["cameras"]           # the pipeline is not told the truth


def test_bursts_and_their_times_reach_the_pipeline(pair):
    """Bursts of consecutive frames at the frame rate, centred on evenly spread instants;
    session.toml names the times file and load_session reads it back exactly."""
    sync, _ = pair
    spec = SessionSpec.from_options(**{k: v for k, v in TINY.items() if k != "processes"})
    t = spec.calibration_times()
    np.testing.assert_allclose(t, [7.49, 7.51, 22.49, 22.51], atol=1e-12)   # 30 s, 2 bursts
    session = load_session(sync)
    assert session.calibration_times == (sync / "calibration" / "times.csv").resolve()
    np.testing.assert_array_equal(session.calibration_frame_times(4), t)
    assert session.time_offsets == {}
    # the default footage stays a time-lapse, with no times file
    lapse = SessionSpec(calibration_frames=4).calibration_times()
    np.testing.assert_allclose(lapse, [3.75, 11.25, 18.75, 26.25])


def test_per_camera_defocus_and_jpeg(tmp_path, pair):
    """A defocused camera loses high-frequency energy, the other is unchanged; JPEG at
    quality 60 changes every image a little (PSNR over 30 dB against the lossless one)."""
    sync, _ = pair
    opts = {k: v for k, v in TINY.items() if k != "calibration_burst"}
    base = make_session(tmp_path / "base", **opts)
    soft = make_session(tmp_path / "soft", blur={"cam_01": 2.0}, **opts)
    jpeg = make_session(tmp_path / "jpeg", jpeg_quality=60, **opts)
    a, s = _digest(base), _digest(soft)
    frame = "calibration/{}/000001.png"
    assert a[frame.format("cam_00")] == s[frame.format("cam_00")]

    def sharpness(folder, cam):
        img = cv2.imread(str(folder / frame.format(cam)), cv2.IMREAD_GRAYSCALE).astype(float)
        return cv2.Laplacian(img, cv2.CV_64F).var()

    assert sharpness(soft, "cam_01") < 0.5 * sharpness(base, "cam_01")
    for cam in ("cam_00", "cam_01"):
        x = cv2.imread(str(base / frame.format(cam))).astype(float)
        y = cv2.imread(str(jpeg / frame.format(cam))).astype(float)
        mse = np.mean((x - y) ** 2)
        assert 0 < mse and 10 * np.log10(255 ** 2 / mse) > 30
    doc = tomllib.loads((soft / "session.toml").read_text())
    assert doc["synthetic"]["blur"] == {"cam_01": 2.0}
    assert load_session(soft).truth is not None and load_session(jpeg).truth is not None


def test_bad_timing_requests():
    with pytest.raises(SessionError, match="cam_07"):
        SessionSpec(cameras=2, time_offsets={"cam_07": 0.01})
    with pytest.raises(SessionError, match="finite"):
        SessionSpec(cameras=2, time_offsets={"cam_01": float("nan")})
    with pytest.raises(SessionError, match="overlap"):
        SessionSpec(calibration_frames=600, calibration_burst=30, calibration_duration=10.0)
    with pytest.raises(SessionError, match="jpeg_quality"):
        SessionSpec(jpeg_quality=0)
    with pytest.raises(SessionError, match="blur"):
        SessionSpec(cameras=2, blur={"cam_01": -1.0})
