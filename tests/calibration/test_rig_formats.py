"""CameraRig.load on the calibration files other tools write: caliscope 0.11.8's own
camera_array.toml (Rodrigues rotations) and its anipose export (fixtures written by caliscope
itself, tests/calibration/fixtures/caliscope_0.11.8/PROVENANCE.txt), older caliscope's
camera_array.toml (3x3 rotations) and project file config.toml ([charuco], [capture_volume],
CreationDate; ../shared/data/caliscope_multicam), and aniposelib's own dump with the tables
Pose2Sim's reader skips. The reference is OpenCV's projectPoints with each file's own numbers,
and aniposelib's projection of its own file.
"""

import logging
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest
import tomli_w

from calibration.rig import CameraRig, RigFileError
from tests.data import shared_data

FIXTURES = Path(__file__).parent / "fixtures" / "caliscope_0.11.8"
POINTS = np.random.default_rng(0).uniform(-0.3, 0.3, (40, 3))  # near caliscope's world origin


def _opencv(table, points=POINTS):
    """cv2.projectPoints with a camera table's own numbers (rotation vector or matrix)."""
    rotation = np.asarray(table["rotation"], dtype=np.float64)
    rvec = cv2.Rodrigues(rotation)[0] if rotation.shape == (3, 3) else rotation
    px, _ = cv2.projectPoints(points, rvec, np.asarray(table["translation"], dtype=np.float64),
                              np.asarray(table["matrix"], dtype=np.float64),
                              np.asarray(table["distortions"], dtype=np.float64))
    return px.reshape(-1, 2)


def _older_camera_array():
    return shared_data("caliscope_multicam") / "post_optimization" / "camera_array.toml"


def test_caliscope_0_11_native_file_with_rodrigues_rotations():
    path = FIXTURES / "camera_array.toml"
    doc = tomllib.loads(path.read_text())
    assert np.asarray(doc["cameras"]["0"]["rotation"]).shape == (3,)  # what 0.11.8 writes
    rig = CameraRig.load(path)
    assert rig.names == ("cam_0", "cam_1", "cam_2", "cam_3")
    for key, table in doc["cameras"].items():
        np.testing.assert_allclose(rig[f"cam_{key}"].project(POINTS), _opencv(table), atol=1e-9)  # px


def test_caliscope_0_11_files_describe_the_older_files_cameras():
    older = CameraRig.load(_older_camera_array())  # 3x3 rotations
    for name in ("camera_array.toml", "camera_array_aniposelib.toml"):
        rig = CameraRig.load(FIXTURES / name)
        assert rig.names == older.names, name
        for a, b in zip(rig, older):
            # caliscope converted the matrices to vectors itself: round-off only
            np.testing.assert_allclose(a.project(POINTS), b.project(POINTS), atol=1e-9, err_msg=name)


def test_older_caliscope_project_file(caplog):
    path = shared_data("caliscope_multicam") / "post_optimization" / "config.toml"
    doc = tomllib.loads(path.read_text())
    assert {"CreationDate", "capture_volume", "charuco"} <= set(doc)  # the real file's extras
    with caplog.at_level(logging.INFO, logger="markerlab"):
        rig = CameraRig.load(path)
    assert rig.names == ("cam_0", "cam_1", "cam_2", "cam_3")
    for k, camera in enumerate(rig):
        np.testing.assert_allclose(camera.project(POINTS), _opencv(doc[f"cam_{k}"]), atol=1e-9)
    notes = [r.getMessage() for r in caplog.records]
    assert any("skipped CreationDate, [capture_volume], [charuco] (not cameras)" in n and str(path) in n
               for n in notes), notes
    older = CameraRig.load(_older_camera_array())
    for a, b in zip(rig, older):
        np.testing.assert_array_equal(a.matrix, b.matrix)
        np.testing.assert_allclose(a.rotation_matrix, b.rotation_matrix, atol=1e-12)


def _aniposelib_dump(tmp_path):
    """aniposelib's own file: a CameraGroup of 3 cameras, dumped by aniposelib."""
    aniposelib = pytest.importorskip("aniposelib", reason="aniposelib (installed by .ci/run) is absent")
    rng = np.random.default_rng(1)
    cameras = []
    for k in range(3):
        cam = aniposelib.cameras.Camera(name=f"cam{k}", size=(1280, 720))
        cam.set_camera_matrix(np.array([[900.0 + 10 * k, 0, 640], [0, 905.0, 360], [0, 0, 1]]))
        cam.set_distortions(np.array([-0.1, 0.02, 0.001, -0.002, 0.0]) * (k + 1))
        cam.set_rotation(rng.normal(0.0, 0.3, 3))
        cam.set_translation(np.array([0.1 * k, -0.05, 2.0]))
        cameras.append(cam)
    group = aniposelib.cameras.CameraGroup(cameras, metadata={"adjusted": True, "error": 0.3})
    path = tmp_path / "anipose.toml"
    group.dump(str(path))
    return group, path


def test_aniposelib_dump_with_the_tables_pose2sim_skips(tmp_path, caplog):
    group, path = _aniposelib_dump(tmp_path)
    doc = tomllib.loads(path.read_text())
    doc = {"CreationDate": "2026-12-20", **doc,
           "charuco": {"columns": 4, "rows": 5, "square_size_override_cm": 5.4},
           "capture_volume": {"stage": 2, "origin_sync_index": 80},
           "checkerboard": {"rows": 6, "columns": 9}}
    path.write_text(tomli_w.dumps(doc))
    with caplog.at_level(logging.INFO, logger="markerlab"):
        rig = CameraRig.load(path)
    assert rig.names == ("cam0", "cam1", "cam2")
    theirs = group.project(POINTS)  # (n_cams, n_points, 2)
    np.testing.assert_allclose(rig.project(POINTS), theirs.reshape(3, -1, 2), atol=1e-9)  # px
    notes = " ".join(r.getMessage() for r in caplog.records)
    assert "skipped CreationDate, [charuco], [capture_volume], [checkerboard] (not cameras)" in notes


def test_camera_table_with_a_rotation_matrix(tmp_path):
    group, path = _aniposelib_dump(tmp_path)
    doc = tomllib.loads(path.read_text())
    for key in ("cam_0", "cam_1", "cam_2"):
        doc[key]["rotation"] = cv2.Rodrigues(np.asarray(doc[key]["rotation"]))[0].tolist()
    path.write_text(tomli_w.dumps(doc))
    rig = CameraRig.load(path)
    np.testing.assert_allclose(rig.project(POINTS), group.project(POINTS).reshape(3, -1, 2), atol=1e-9)
    doc["cam_1"]["rotation"] = (2.0 * np.eye(3)).tolist()
    path.write_text(tomli_w.dumps(doc))
    with pytest.raises(RigFileError, match=r"table \[cam_1\].*Rodrigues vector or a finite proper rotation"):
        CameraRig.load(path)


def test_binary_file_is_one_clear_error(tmp_path):
    path = tmp_path / "calibration.toml"
    path.write_bytes(bytes(range(256)) * 4)  # e.g. a video given as --calibration
    with pytest.raises(RigFileError, match=r"expected the calibration file as UTF-8 text"):
        CameraRig.load(path)
