"""Whole-trial detection on a small rendered 2-camera trial with known corners."""

import os

import cv2
import numpy as np
import pytest

import capture.trial_detection as dt
from capture.sources import MultiCameraSource
from capture.trial_detection import (
    CameraDetections,
    TrackingSettings,
    TrialDetectionSettings,
    detect_trial,
)
from kinematics.validation import MarkerlabError
from synthetic_images.exact import (
    homography_to,
    random_tag_corners,
    render_discs,
    render_tags,
    tag_bits,
)

DICT = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
MARKERS = {"RTH1": 10, "RTH2": 11, "RSH1": 12}
N_FRAMES = 24
GONE = range(8, 13)            # RSH1's tag is out of view of camera "b" in these frames
SIZE = (320, 200)


def _truth_corners(rng_seed=0):
    rng = np.random.default_rng(rng_seed)
    base = {tag: random_tag_corners(rng, (60 + 90 * k, 90), 36, tilt=0.3) for k, tag in enumerate([10, 11, 12])}
    out = np.zeros((2, N_FRAMES, 3, 4, 2))
    for c in range(2):
        for t in range(N_FRAMES):
            shift = np.array([1.0 * t, 0.8 * t * (1 if c == 0 else -1) + 20 * c])
            for k, tag in enumerate([10, 11, 12]):
                centre = base[tag].mean(0)
                ang = 0.02 * t * (k + 1)
                R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
                out[c, t, k] = (base[tag] - centre) @ R.T + centre + shift
    return out


@pytest.fixture(scope="module")
def trial(tmp_path_factory):
    root = tmp_path_factory.mktemp("trial")
    truth = _truth_corners()
    rng = np.random.default_rng(1)
    for c, name in enumerate(["a", "b"]):
        folder = root / name
        folder.mkdir()
        for t in range(N_FRAMES):
            tags = [(tag_bits(DICT, tag), homography_to(truth[c, t, k])) for k, tag in enumerate([10, 11, 12])
                    if not (name == "b" and tag == 12 and t in GONE)]
            grey = render_tags(SIZE, tags, supersample=4) * 0.8 + 25
            bgr = np.repeat(grey[..., None], 3, axis=2)
            bgr = render_discs(SIZE, [((280.0 - 2 * t, 170.0 + 0.5 * c), 6.0, (40, 30, 220))], base=bgr,
                               supersample=4)
            img = np.clip(np.rint(bgr + rng.normal(0, 1.5, bgr.shape)), 0, 255).astype(np.uint8)
            cv2.imwrite(str(folder / f"frame_{t}.png"), img)
    return root, truth


def _sources(root):
    return MultiCameraSource({"a": root / "a", "b": root / "b"})


def test_observations_match_the_truth_and_unseen_is_nan(trial):
    root, truth = trial
    with pytest.warns(UserWarning, match=r"never seen .*\['LASI'\]"):
        res = detect_trial(_sources(root), MARKERS, labels=["RTH1", "RTH1_c0", "RSH1_c2", "red", "LASI"],
                           colours=["red"], n_workers=1, progress=False,
                           tracking=TrackingSettings(enabled=False))
    obs = res.observations
    assert obs.shape == (2, N_FRAMES, 5, 2) and res.cameras == ["a", "b"]
    H = [[homography_to(truth[c, t, 0]) for t in range(N_FRAMES)] for c in range(2)]
    centre = np.array([[(h @ [0.5, 0.5, 1])[:2] / (h @ [0.5, 0.5, 1])[2] for h in row] for row in H])
    err_c = obs[:, :, 0] - centre
    err_k = obs[:, :, 1] - truth[:, :, 0, 0]
    assert np.sqrt((err_c ** 2).sum(-1).mean()) < 0.08       # px; exact renders, edge fit
    assert np.sqrt((err_k ** 2).sum(-1).mean()) < 0.1
    gone = np.array([t in GONE for t in range(N_FRAMES)])
    assert np.isnan(obs[1, gone, 2]).all() and np.isfinite(obs[1, ~gone, 2]).all()
    assert np.isfinite(obs[0, :, 2]).all()
    red_truth = np.array([[[280.0 - 2 * t, 170.0 + 0.5 * c] for t in range(N_FRAMES)] for c in range(2)])
    np.testing.assert_allclose(obs[:, :, 3], red_truth, atol=0.05)   # colour disc centroids
    assert np.isnan(obs[:, :, 4]).all()                               # not in the marker set


def test_tracking_finds_the_same_points_with_fewer_full_frames(trial):
    root, _ = trial
    full = detect_trial(_sources(root), MARKERS, n_workers=1, progress=False,
                        tracking=TrackingSettings(enabled=False))
    settings = TrialDetectionSettings(tracking=TrackingSettings(full_frame_every=10), n_workers=1)
    tracked = detect_trial(_sources(root), MARKERS, settings=settings, progress=False)
    assert full.per_camera["a"].n_full == N_FRAMES
    assert tracked.per_camera["a"].n_full == 3                   # frames 0, 10, 20
    a_f, a_t = full.observations, tracked.observations
    # camera b loses RSH1 at frame 8 (a full-frame search finds it gone); the tracked search keeps
    # looking where it would be, so it is found again in frame 13, as soon as it is back in view
    seen_f, seen_t = np.isfinite(a_f[..., 0]), np.isfinite(a_t[..., 0])
    np.testing.assert_array_equal(seen_t, seen_f)
    n_full_b = tracked.per_camera["b"].n_full
    assert n_full_b == 4                                          # frames 0, 8, 12 (retry), 22
    # without the search where lost tags would be, it is found at the next whole-frame retry (16)
    slow = detect_trial(_sources(root), MARKERS, n_workers=1, progress=False,
                        tracking=TrackingSettings(full_frame_every=10, reacquire_frames=0))
    late = np.argwhere(seen_f & ~np.isfinite(slow.observations[..., 0]))
    assert set(late[:, 0]) == {1} and set(late[:, 1]) == {13, 14, 15}
    both = seen_f & seen_t
    np.testing.assert_allclose(a_t[both], a_f[both], atol=0.02)  # crops vs full frame: same refined corners


def test_parallel_workers_give_the_same_result(trial):
    root, _ = trial
    one = detect_trial(_sources(root), MARKERS, n_workers=1, progress=False, chunk_frames=12)
    two = detect_trial(_sources(root), MARKERS, n_workers=2, progress=False, chunk_frames=12)
    np.testing.assert_array_equal(one.observations, two.observations)


def test_cache_is_reused_and_invalidated(trial, tmp_path, monkeypatch):
    root, _ = trial
    out = tmp_path / "out"
    first = detect_trial(_sources(root), MARKERS, out=out, n_workers=1, progress=False)
    assert sorted(p.name for p in (out / "detections").iterdir()) == ["a.npz", "b.npz"]

    calls = []
    real = dt.detect_camera

    def counting(*args, **kwargs):
        calls.append(kwargs.get("camera"))
        return real(*args, **kwargs)

    monkeypatch.setattr(dt, "detect_camera", counting)
    # other labels: no detection, same points
    again = detect_trial(_sources(root), MARKERS, labels=["RTH2", "RTH1"], out=out, n_workers=1, progress=False)
    assert calls == []
    np.testing.assert_array_equal(again.observations[:, :, 1], first.observations[:, :, 0])
    # other refinement: stale, detected again
    detect_trial(_sources(root), MARKERS, out=out, refine="subpix", n_workers=1, progress=False)
    assert sorted(calls) == ["a", "b"]
    # a changed source file makes its camera's cache stale
    calls.clear()
    detect_trial(_sources(root), MARKERS, out=out, refine="subpix", n_workers=1, progress=False)
    assert calls == []
    # an edited file gets a modification time later than any of the folder's (the fixture's
    # frames are written over more than a second on a busy machine)
    f = root / "b" / "frame_3.png"
    newest = max(g.stat().st_mtime_ns for g in (root / "b").iterdir())
    os.utime(f, ns=(f.stat().st_atime_ns, newest + 10 ** 9))
    detect_trial(_sources(root), MARKERS, out=out, refine="subpix", n_workers=1, progress=False)
    assert calls == ["b"]


def test_interrupted_run_keeps_finished_chunks(trial, tmp_path, monkeypatch):
    root, _ = trial
    out = tmp_path / "out"
    real = dt.detect_camera
    calls = []

    def crashing(*args, **kwargs):
        calls.append((kwargs["camera"], kwargs["start"]))
        if kwargs["camera"] == "b" and kwargs["start"] == 8:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(dt, "detect_camera", crashing)
    with pytest.raises(KeyboardInterrupt):
        detect_trial(_sources(root), MARKERS, out=out, n_workers=1, chunk_frames=8, progress=False)
    parts = sorted(p.name for p in (out / "detections").iterdir())
    assert parts == ["a.part-0-8.npz", "a.part-16-24.npz", "a.part-8-16.npz", "b.part-0-8.npz"]
    calls.clear()
    monkeypatch.setattr(dt, "detect_camera", lambda *a, **k: (calls.append((k["camera"], k["start"])),
                                                              real(*a, **k))[1])
    res = detect_trial(_sources(root), MARKERS, out=out, n_workers=1, chunk_frames=8, progress=False)
    assert calls == [("b", 8), ("b", 16)]
    assert sorted(p.name for p in (out / "detections").iterdir()) == ["a.npz", "b.npz"]
    ref = detect_trial(_sources(root), MARKERS, n_workers=1, chunk_frames=8, progress=False)
    np.testing.assert_array_equal(res.observations, ref.observations)


def test_cache_file_round_trip_and_padding(tmp_path):
    d = CameraDetections("c", 5, 9, np.array([5, 5, 7]), np.array([1, 2, 1]),
                         np.arange(24, dtype=float).reshape(3, 4, 2), np.array([6]), np.array([0]),
                         np.array([[3.0, 4.0]]), ["red"], 2)
    d.save(tmp_path / "c.npz", {"version": 1})
    back = CameraDetections.load(tmp_path / "c.npz", {"version": 1})
    assert back is not None and back.colour_names == ["red"] and back.start == 5
    assert CameraDetections.load(tmp_path / "c.npz", {"version": 2}) is None
    assert CameraDetections.load(tmp_path / "missing.npz") is None
    ids, corners = back.padded()
    assert ids.tolist() == [[1, 2], [-1, -1], [1, -1], [-1, -1]]
    assert np.isnan(corners[1]).all()
    obs = back.observations({"T": 1}, ["T_c0", "red"])
    np.testing.assert_allclose(obs[0, 0], [0, 1])
    np.testing.assert_allclose(obs[2, 0], [16, 17])
    np.testing.assert_allclose(obs[1, 1], [3, 4])
    assert np.isnan(obs[0, 1]).all()


def test_bad_input(trial):
    root, _ = trial
    with pytest.raises(MarkerlabError, match="No camera model for camera 'a'"):
        detect_trial(_sources(root), MARKERS, cameras={}, n_workers=1, progress=False)
    with pytest.raises(MarkerlabError, match="Unknown colour 'mauve'"):
        detect_trial(_sources(root), MARKERS, colours=["mauve"], n_workers=1, progress=False)
    with pytest.raises(MarkerlabError, match="does not exist"):
        detect_trial({"a": root / "nope"}, MARKERS, n_workers=1, progress=False)
    with pytest.warns(UserWarning, match="never seen"):
        detect_trial(_sources(root), {"X": 99}, n_workers=1, progress=False)
    with pytest.raises(TypeError, match="unexpected keyword argument 'workers'.*n_workers"):
        detect_trial(_sources(root), MARKERS, workers=1, progress=False)


def test_unreadable_frame_in_a_worker_names_camera_and_frame(trial, tmp_path):
    import shutil

    from capture.sources import FrameSourceError

    root, _ = trial
    for cam in ("a", "b"):
        shutil.copytree(root / cam, tmp_path / cam)
    (tmp_path / "b" / "frame_5.png").write_bytes(b"broken")
    with pytest.raises(FrameSourceError, match=r"Camera 'b': could not read frame 5 \(frame_5.png\)"):
        detect_trial(_sources(tmp_path), MARKERS, n_workers=2, chunk_frames=12, progress=False)


def test_colour_only_marker_set(trial, monkeypatch):
    from capture.colour import DEFAULT_COLOURS
    from capture.detection import TagDetector

    root, _ = trial
    monkeypatch.setattr(TagDetector, "detect_raw", lambda *a, **k: pytest.fail("tags searched"))
    res = detect_trial(_sources(root), {}, colours={"RASI": DEFAULT_COLOURS["red"]}, n_workers=1,
                       progress=False)
    assert res.labels == ["RASI"]
    red_truth = np.array([[[280.0 - 2 * t, 170.0 + 0.5 * c] for t in range(N_FRAMES)] for c in range(2)])
    np.testing.assert_allclose(res.observations[:, :, 0], red_truth, atol=0.05)


def test_script_without_main_guard_runs_workers(trial, tmp_path):
    """Worker processes are fresh interpreters that do not re-import the main script: a script
    without a main guard detects with 2 workers and gets what one process gets."""
    import subprocess
    import sys
    from pathlib import Path

    root, _ = trial
    script = tmp_path / "unguarded.py"
    out = tmp_path / "two.npy"
    script.write_text(
        "import numpy as np\n"
        "from capture.trial_detection import detect_trial\n"
        f"res = detect_trial({{'a': {str(root / 'a')!r}, 'b': {str(root / 'b')!r}}}, {MARKERS!r},\n"
        "                   n_workers=2, chunk_frames=12, progress=False)\n"
        f"np.save({str(out)!r}, res.observations)\n")
    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300, env={**os.environ, "PYTHONPATH": str(repo)})
    assert proc.returncode == 0, proc.stderr
    one = detect_trial(_sources(root), MARKERS, n_workers=1, progress=False, chunk_frames=12)
    np.testing.assert_array_equal(np.load(out), one.observations)


DICT_4 = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
SMALL_FRAMES = 12


@pytest.fixture(scope="module")
def small_trial(tmp_path_factory):
    """One camera, 8 tags drifting 1 px per frame and shrinking from 17 to 11 px (walking away),
    blurred and noisy."""
    root = tmp_path_factory.mktemp("small")
    rng = np.random.default_rng(5)
    base = [random_tag_corners(rng, (30 + 40 * (k % 4), 40 + 70 * (k // 4)), 17, tilt=0.5) for k in range(8)]
    scale = np.linspace(1, 11 / 17, SMALL_FRAMES)
    truth = np.array([[(c - c.mean(0)) * scale[t] + c.mean(0) + [1.0 * t, 0.5 * t] for c in base]
                      for t in range(SMALL_FRAMES)])
    (root / "s").mkdir()
    for t in range(SMALL_FRAMES):
        img = render_tags((200, 160), [(tag_bits(DICT_4, k), homography_to(truth[t, k])) for k in range(8)],
                          supersample=4, margin=0.3) * 0.8 + 25
        img = cv2.GaussianBlur(img, (0, 0), 0.6) + rng.normal(0, 2, img.shape)
        cv2.imwrite(str(root / "s" / f"frame_{t:02d}.png"), np.clip(np.rint(img), 0, 255).astype(np.uint8))
    return root, truth


def test_small_tags_are_tracked_upsampled(small_trial, tmp_path, monkeypatch):
    root, truth = small_trial
    markers = {f"T{k}": k for k in range(8)}
    labels = [f"T{k}_c{i}" for k in range(8) for i in range(4)]
    src = MultiCameraSource({"s": root / "s"})
    out = tmp_path / "out"
    kw = dict(labels=labels, n_workers=1, progress=False, out=out)
    up = detect_trial(src, markers, "DICT_4X4_50", **kw).observations[0]
    calls = []
    real = dt.detect_camera
    monkeypatch.setattr(dt, "detect_camera", lambda *a, **k: (calls.append(k["camera"]), real(*a, **k))[1])
    plain = detect_trial(src, markers, "DICT_4X4_50", upsample_below=0, **kw).observations[0]
    assert calls == ["s"]                                 # the setting invalidates the cache
    want = truth.reshape(SMALL_FRAMES, 32, 2)
    seen_up, seen_plain = np.isfinite(up[..., 0]), np.isfinite(plain[..., 0])
    # tracked crops decoded at twice their size keep every tag down to 11 px; at their own
    # size 28 of the 384 corners are lost (most in the last frame)
    assert seen_up.all() and seen_plain.sum() <= 370
    err = up - want
    assert np.abs(err).max() < 0.8 and np.sqrt((err ** 2).sum(-1).mean()) < 0.25     # px


def test_the_public_detect_trial_is_the_function_whatever_was_imported_first():
    # the module is capture.trial_detection, so importing it never shadows capture.detect_trial
    import subprocess
    import sys

    code = ("import capture.trial_detection, capture.triangulation\n"
            "from capture import detect_trial, triangulate\n"
            "assert callable(detect_trial) and callable(triangulate), (detect_trial, triangulate)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
