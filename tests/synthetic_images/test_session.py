"""Session folders: layout, schema, truth consistent with the images, determinism."""

import hashlib
import tomllib
from dataclasses import replace

import cv2
import numpy as np
import pytest

from calibration.rig import CameraRig
from kinematics.io import read_angles_csv
from kinematics.model import load_model
from synthetic_images.session import SessionError, SessionSpec, make_session
from synthetic_images.subject import MEDIAL

SMALL = dict(cameras=2, size=(320, 180), frames=3, static_frames=1, calibration_frames=2,
             images=True, processes=1)


def _digest(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return make_session(tmp_path_factory.mktemp("s") / "session", **SMALL)


def test_layout_and_schema(small):
    doc = tomllib.loads((small / "session.toml").read_text())
    names = doc["cameras"]["names"]
    assert names == ["cam_00", "cam_01"] and doc["session"]["frame_rate"] == 50.0
    for name in names:
        assert len(list((small / doc["cameras"]["calibration"][name]).glob("*.png"))) == 2
        assert (small / doc["cameras"]["floor"][name]).is_file()
        for trial in doc["trials"].values():
            assert len(list((small / trial["videos"][name]).glob("*.png"))) == trial["frames"]
    assert doc["static_trial"] == "static" and doc["trials"]["static"]["static"] is True
    assert doc["markers"]["kind"] == "aruco" and doc["markers"]["tag_size"] == pytest.approx(0.07)
    ids = doc["markers"]["ids"]
    assert len(set(ids.values())) == len(ids) and "RTH1" in ids and "LMMA" in ids
    assert not set(MEDIAL) & set(doc["trials"]["walking"]["landmarks"])
    for key in ("squares", "square_length", "marker_length", "dictionary", "inverted", "legacy"):
        assert key in doc["calibration_board"] and key in doc["floor_board"]
    rig = CameraRig.load(small / "truth" / "calibration.toml")
    assert rig.names == tuple(names)


def test_tag_sizes_in_session_toml_are_the_printed_sizes(small):
    """Tags printed at their own size are listed in [markers.tag_sizes]; the truth's corners are
    that far apart (and the cluster tags are tag_size apart)."""
    doc = tomllib.loads((small / "session.toml").read_text())
    sizes = doc["markers"]["tag_sizes"]
    assert sizes and set(sizes) <= set(doc["markers"]["ids"])
    rows = [line.split(",") for line in (small / "truth" / "static" / "markers.csv").read_text().splitlines()[1:]]
    pos = {lab: np.array([float(v) for v in xyz]) for frame, lab, *xyz in rows if frame == "0"}
    for label in [*sizes, "RTH1"]:
        side = np.linalg.norm(pos[f"{label}_c1"] - pos[f"{label}_c0"])
        assert side == pytest.approx(sizes.get(label, doc["markers"]["tag_size"]), abs=1e-9), label


def test_truth_files(small):
    model = load_model()
    for trial, n in (("static", 1), ("walking", 3)):
        folder = small / "truth" / trial
        lines = (folder / "markers.csv").read_text().splitlines()
        assert lines[0] == "frame,label,x,y,z"
        labels = {line.split(",")[1] for line in lines[1:]}
        assert {"RTH1", "RTH1_c0", "RTH1_c3", "RASI_c2"} <= labels
        assert (trial == "static") == ("RMFE" in labels)
        assert len(lines) - 1 == n * len(labels)
        poses = np.load(folder / "poses.npz")
        assert set(poses.files) == set(model.segments)
        assert poses["pelvis"].shape == (n, 4, 4) and np.all(np.isfinite(poses["foot_l"]))
        time, angles = read_angles_csv(folder / "angles.csv")
        assert list(angles) == model.angle_columns and time.shape == (n,)
        proj = np.load(folder / "projections.npz")
        assert proj["uv"].shape == (2, n, len(labels), 2)
        assert proj["visible"].dtype == bool
        np.testing.assert_array_equal(proj["visible"], proj["in_image"] & proj["facing"] & proj["unoccluded"])
    board = np.load(small / "truth" / "calibration" / "board.npz")
    assert board["T_lab_board"].shape == (2, 4, 4) and board["uv"].shape[:2] == (2, 2)


def test_same_seed_same_bytes(small, tmp_path):
    again = make_session(tmp_path / "again", **{**SMALL, "processes": 2})   # worker processes
    assert _digest(again) == _digest(small)
    other = make_session(tmp_path / "other", **{**SMALL, "seed": 1})
    assert _digest(other) != _digest(small)


def test_spec_or_keywords_give_the_same_session(small, tmp_path):
    spec = SessionSpec(**{k: v for k, v in SMALL.items() if k != "processes"})
    assert _digest(make_session(tmp_path / "spec", spec, processes=1)) == _digest(small)
    assert SessionSpec.from_options(spec, seed=4) == replace(spec, seed=4)
    board = {"squares": [5, 4], "square_length": 0.1, "marker_length": 0.07, "dictionary": "DICT_4X4_50"}
    assert SessionSpec(calibration_board=board).calibration_board.squares == (5, 4)
    assert SessionSpec(floor_board=None).floor_board == SessionSpec().floor_board
    with pytest.raises(SessionError, match=r"Unknown session option\(s\) 'camera'.*fields of SessionSpec: "
                                           r"cameras, size, frames"):
        make_session(tmp_path / "typo", camera=3)
    assert not (tmp_path / "typo").exists()


def test_truth_matches_what_opencv_detects(tmp_path):
    """In a clean full-size frame every tag OpenCV finds is one the truth calls visible; an
    unoccluded one of 20 px or more is at its true place (OpenCV's SUBPIX corners carry
    0.2-0.9 px of bias and more on foreshortened tags, hence 1.5 px; where another print
    touches a tag's quiet zone (a neighbouring foot tag in this frame), OpenCV's corner
    next to it is pulled by about 2 px, hence 2.5 px for the worst corner of a tag), and most
    visible tags of 25 px or more are found."""
    out = make_session(tmp_path / "full", cameras=2, frames=1, static_frames=1, calibration_frames=1,
                       images=True, noise=0.0, blur=0.0, processes=1)
    doc = tomllib.loads((out / "session.toml").read_text())
    by_id = {v: k for k, v in doc["markers"]["ids"].items()}
    proj = np.load(out / "truth" / "walking" / "projections.npz")
    labels = list(proj["labels"])
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    found_visible, n_visible_large, n_found_large = 0, 0, 0
    for k, name in enumerate(doc["cameras"]["names"]):
        img = cv2.imread(str(out / doc["trials"]["walking"]["videos"][name] / "000000.png"))
        corners, ids, _ = detector.detectMarkers(img)
        ids = [] if ids is None else ids.ravel().tolist()
        found = {by_id[i]: c.reshape(4, 2) for i, c in zip(ids, corners)}
        for label, c in found.items():
            idx = [labels.index(f"{label}_c{j}") for j in range(4)]
            assert proj["visible"][k, 0, labels.index(label)], label
            uv = proj["uv"][k, 0, idx]
            sides = np.linalg.norm(np.roll(uv, -1, axis=0) - uv, axis=1)
            if proj["visible"][k, 0, idx].all() and sides.min() >= 20:
                err = np.linalg.norm(c - uv, axis=1)
                assert np.sort(err)[2] < 1.5 and err.max() < 2.5, (label, err)
                found_visible += 1
        for label in doc["markers"]["ids"]:
            if label not in labels or not proj["visible"][k, 0, labels.index(label)]:
                continue
            uv = proj["uv"][k, 0, [labels.index(f"{label}_c{j}") for j in range(4)]]
            if np.linalg.norm(np.roll(uv, -1, axis=0) - uv, axis=1).min() >= 25:
                n_visible_large += 1
                n_found_large += label in found
    assert found_visible >= 10
    assert n_found_large >= 0.7 * n_visible_large


@pytest.fixture(scope="module")
def spheres(tmp_path_factory):
    """Small sphere sessions: three colour groups; and retro-reflective spheres."""
    root = tmp_path_factory.mktemp("spheres")
    return (make_session(root / "three", markers="spheres", colours=3, **SMALL),
            make_session(root / "reflective", markers="spheres", reflective=True, **SMALL))


def test_sphere_sessions(spheres):
    """session.toml names every sphere's colour group (one name for all with one group); the
    truth has sphere centres only (no tag corners); the reflective trials are dark but for the
    spheres, their calibration footage is not."""
    three, reflective = spheres
    doc = tomllib.loads((three / "session.toml").read_text())
    m = doc["markers"]
    assert m["kind"] == "spheres" and m["sphere_diameter"] == pytest.approx(0.025)
    assert "ids" not in m and "dictionary" not in m
    assert set(m["colours"].values()) == {"red", "green", "blue"}
    assert (m["colours"]["LASI"], m["colours"]["RASI"], m["colours"]["SAC2"]) == ("red", "green", "blue")
    lines = (three / "truth" / "walking" / "markers.csv").read_text().splitlines()[1:]
    labels = {line.split(",")[1] for line in lines}
    assert labels == set(m["colours"]) - set(MEDIAL)
    proj = np.load(three / "truth" / "walking" / "projections.npz")
    assert proj["facing"].all()                                  # spheres face every camera
    doc = tomllib.loads((reflective / "session.toml").read_text())
    assert doc["markers"]["colours"] == "bright"
    name = doc["cameras"]["names"][0]
    trial = cv2.imread(str(reflective / doc["trials"]["walking"]["videos"][name] / "000000.png"))
    calib = cv2.imread(str(next((reflective / doc["cameras"]["calibration"][name]).glob("*.png"))))
    assert np.percentile(trial, 99) < 40 and trial.max() == 255
    assert np.percentile(calib, 50) > 2 * np.percentile(trial, 50)
    with pytest.raises(SessionError, match="colours"):
        SessionSpec(markers="aruco", colours=3)
    with pytest.raises(SessionError, match="reflective"):
        SessionSpec(markers="colour", reflective=True)
    with pytest.raises(SessionError, match="colours"):
        SessionSpec(markers="spheres", reflective=True, colours=2)


def test_truth_matches_the_sphere_blobs():
    """A full-size walking frame of white spheres: every blob found is at a sphere the truth
    calls visible, and most visible spheres are found."""
    from capture.blobs import detect_blobs
    from synthetic_images.render import CameraRenderer, finish, point_visibility

    spec = SessionSpec(markers="spheres", frames=10)
    trial = spec.trials()[1]
    found_visible = n_visible = n_found = 0
    for cam in spec.rig()[:2]:
        _, _, geo = spec.geometry(trial, np.array([0.1]))
        img = finish(CameraRenderer(cam, supersample=1, static=spec.room()).render(geo.objects(0)))
        labels = list(geo.points)
        pos = np.stack([geo.points[k] for k in labels], axis=1)
        vis = point_visibility(cam, pos, owners=[geo.owners[k] for k in labels],
                               capsules=(np.stack([c[1] for c in geo.capsules], axis=1),
                                         np.stack([c[2] for c in geo.capsules], axis=1),
                                         np.array([c[3] for c in geo.capsules])),
                               plates=(np.stack([p[1] for p in geo.plates], axis=1),
                                       np.array([p[2].extent for p in geo.plates])),
                               spheres=(np.stack([s[1] for s in geo.spheres], axis=1),
                                        np.array([s[2] for s in geo.spheres])))
        blobs = detect_blobs(img, ["white"], camera=cam)
        uv, seen = vis["uv"][0], vis["visible"][0]
        d = np.linalg.norm(blobs.centres[:, None] - uv[None], axis=-1)
        nearest = d.argmin(axis=1)
        assert np.all(seen[nearest[~blobs.split]])
        ok = ~blobs.split & (d.min(axis=1) < 1.0)
        assert ok.sum() >= 0.8 * (~blobs.split).sum()
        found_visible += ok.sum()
        n_visible += seen.sum()
        n_found += len(np.unique(nearest[d.min(axis=1) < 1.0]))
    assert found_visible >= 30 and n_found >= 0.85 * n_visible     # measured 45 of 46


def test_motion_blur_and_custom_boards(tmp_path):
    clean = dict(SMALL, noise=0.0)
    sharp = make_session(tmp_path / "sharp", **clean)
    board = {"squares": [5, 4], "square_length": 0.1, "marker_length": 0.07,
             "dictionary": "DICT_4X4_50", "inverted": True, "legacy": True}
    blurred = make_session(tmp_path / "blurred", motion_blur=3, calibration_board=board, **clean)
    a, b = _digest(sharp), _digest(blurred)
    # a standing subject does not smear; a walking one does
    assert a["trials/static/cam_00/000000.png"] == b["trials/static/cam_00/000000.png"]
    assert a["trials/walking/cam_00/000001.png"] != b["trials/walking/cam_00/000001.png"]
    doc = tomllib.loads((blurred / "session.toml").read_text())
    assert doc["calibration_board"]["squares"] == [5, 4] and doc["calibration_board"]["legacy"] is True
    assert doc["calibration_board"]["inverted"] is True and doc["synthetic"]["motion_blur"] == 3


def test_video_output(tmp_path):
    out = make_session(tmp_path / "video", **{**SMALL, "images": False})
    doc = tomllib.loads((out / "session.toml").read_text())
    path = out / doc["trials"]["walking"]["videos"]["cam_00"]
    assert path.suffix == ".mp4"
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 3


def test_bad_requests(small):
    with pytest.raises(SessionError, match="not empty"):
        make_session(small, **SMALL)
    with pytest.raises(SessionError, match="markers"):
        make_session(small.parent / "x", **{**SMALL, "markers": "paint"})
    with pytest.raises(SessionError, match="cameras"):
        make_session(small.parent / "y", **{**SMALL, "cameras": 1})
