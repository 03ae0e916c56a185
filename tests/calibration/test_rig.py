"""Tests of calibration.rig: the container, anipose/Pose2Sim and caliscope calibration files."""

import csv
import tomllib

import numpy as np
import pytest
import tomli_w

from calibration.camera import Camera
from calibration.rig import CameraRig, RigError, RigFileError
from tests.data import shared_data

K = [[1000.0, 0.0, 640.0], [0.0, 1000.0, 360.0], [0.0, 0.0, 1.0]]
CALISCOPE_FX = {"cam_0": 903.55, "cam_1": 760.33, "cam_2": 650.80, "cam_3": 639.88}  # README


def ring(n, seed=0):
    """n cameras on a circle looking at the origin, with assorted distortion models."""
    rng = np.random.default_rng(seed)
    lengths = (0, 4, 5, 8, 12, 14)
    cameras = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = [3 * np.cos(a), 3 * np.sin(a), 1.5 + 0.1 * i]
        if i % 7 == 6:
            dist, model = rng.normal(0, 0.01, 4), "fisheye"
        else:
            dist, model = rng.normal(0, 0.01, lengths[i % 6]), "pinhole"
        cameras.append(Camera.look_at(f"camera {chr(65 + i)}", (1280, 720), K, eye, [0, 0, 1],
                                      distortion=dist, model=model))
    return CameraRig(cameras)


def test_container_behaviour():
    rig = ring(3)
    assert len(rig) == 3 and rig.names == ("camera A", "camera B", "camera C")
    assert [c.name for c in rig] == list(rig.names)
    assert rig["camera B"] is rig[1] and rig.index("camera C") == 2 and "camera A" in rig
    assert rig.subset(["camera C", "camera A"]).names == ("camera C", "camera A")
    with pytest.raises(KeyError, match="No camera named 'D'.*camera A"):
        rig["D"]
    with pytest.raises(RigError, match="unique camera names.*'camera A'"):
        CameraRig([rig[0], rig[1], rig[0]])
    with pytest.raises(RigError, match="at least one camera"):
        CameraRig([])
    with pytest.raises(RigError, match="Camera objects"):
        CameraRig([rig[0], "camera B"])


def test_project_stacks_cameras():
    rig = ring(4)
    p = np.random.default_rng(1).uniform(-0.5, 0.5, (5, 7, 3)) + [0, 0, 1]
    px, J = rig.project(p, return_jacobian=True)
    assert px.shape == (4, 5, 7, 2) and J.shape == (4, 5, 7, 2, 3)
    np.testing.assert_array_equal(px[2], rig[2].project(p))


def test_anipose_round_trip_keeps_order_of_twelve_cameras(tmp_path):
    rig = ring(12)
    path = rig.save(tmp_path / "calibration.toml", metadata={"error": 0.42})
    doc = tomllib.loads(path.read_text())
    assert list(doc) == [f"cam_{i:02d}" for i in range(12)] + ["metadata"]
    assert doc["metadata"]["units"] == "m" and doc["metadata"]["error"] == 0.42
    assert doc["cam_06"]["fisheye"] is True and doc["cam_00"]["fisheye"] is False
    again = CameraRig.load(path)
    assert again == rig                          # floats written with repr round-trip exactly
    assert [p.name for p in tmp_path.iterdir()] == ["calibration.toml"]   # no temp file left


def test_loader_keeps_file_order_not_sorted_names(tmp_path):
    text = "\n".join(
        f'[{section}]\nname = "{name}"\nsize = [640, 480]\nmatrix = [[500.0, 0.0, 320.0], '
        f'[0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]\ndistortion = [0.0, 0.0, 0.0, 0.0, 0.0]\n'
        f'rotation = [0.0, 0.0, 0.0]\ntranslation = [{i}.0, 0.0, 0.0]\n'
        for i, (section, name) in enumerate([("cam_2", "B"), ("cam_10", "A"), ("cam_1", "C")]))
    (tmp_path / "c.toml").write_text(text + "\n[metadata]\nadjusted = false\nerror = 0.0\n")
    rig = CameraRig.load(tmp_path / "c.toml")
    assert rig.names == ("B", "A", "C") and rig["C"].translation[0] == 2.0


def test_reads_a_pose2sim_file_in_millimetres(tmp_path):
    # Pose2Sim writes float sizes and a fisheye flag; "distortion" is read as "distortions".
    (tmp_path / "Calib.toml").write_text(
        '[int_cam01_img]\nname = "int_cam01_img"\nsize = [ 1088.0, 1920.0]\n'
        'matrix = [[1680.0, 0.0, 544.0], [0.0, 1680.0, 960.0], [0.0, 0.0, 1.0]]\n'
        'distortions = [-0.05, 0.1, 0.001, -0.0005]\nrotation = [1.6, 0.9, -0.6]\n'
        'translation = [500.0, 250.0, 4000.0]\nfisheye = false\n\n'
        '[metadata]\nadjusted = false\nerror = 0.0\nunits = "mm"\n')
    camera = CameraRig.load(tmp_path / "Calib.toml")["int_cam01_img"]
    np.testing.assert_allclose(camera.translation, [0.5, 0.25, 4.0])  # mm -> m
    assert camera.size == (1088, 1920) and camera.distortion.shape == (4,)
    (tmp_path / "Calib.toml").write_text(
        (tmp_path / "Calib.toml").read_text().replace("[ 1088.0, 1920.0]", "[ 1088.5, 1920.0]"))
    with pytest.raises(RigFileError, match=r"\[int_cam01_img\].*size.*two positive integers"):
        CameraRig.load(tmp_path / "Calib.toml")


def test_millimetre_looking_file_without_units_warns(tmp_path):
    rig = CameraRig([Camera("c", (1280, 720), K, (), [0, 0, 0], [100.0, 2000.0, 3000.0])])
    path = rig.save(tmp_path / "c.toml")
    path.write_text(path.read_text().replace('units = "m"\n', ""))
    with pytest.warns(UserWarning, match='units = "mm"'):
        CameraRig.load(path)


def test_aniposelib_reads_what_we_write_and_we_read_what_it_writes(tmp_path):
    aniposelib = pytest.importorskip("aniposelib")
    # 12 cameras named against sorted order: aniposelib sorts tables, our cam_00.. keep order
    # with our extra keys, pixel_noise and lab_frame_covariance, which aniposelib ignores
    lab = np.diag([1e-8, 1e-8, 2e-8, 4e-10, 4e-10, 9e-10])
    rig = CameraRig([Camera(f"view {11 - i}", (1280, 720), K, [0.01 * i, -0.02, 0.001, 0.0, 0.01],
                            c.rotation, c.translation, pixel_noise=0.2 + 0.01 * i,
                            lab_frame_covariance=lab)
                     for i, c in enumerate(ring(12))])
    path = rig.save(tmp_path / "calibration.toml")
    assert "pixel_noise = 0.2" in path.read_text() and "lab_frame_covariance" in path.read_text()
    group = aniposelib.cameras.CameraGroup.load(str(path))
    assert group.get_names() == list(rig.names)     # zero-padded tables survive its sorting
    p = np.random.default_rng(2).uniform(-0.5, 0.5, (50, 3)) + [0, 0, 1]
    theirs = group.project(p)
    np.testing.assert_allclose(theirs, rig.project(p), atol=1e-9)   # px
    group.dump(str(tmp_path / "theirs.toml"))
    back = CameraRig.load(tmp_path / "theirs.toml")
    assert back.names == rig.names
    assert all(c.pixel_noise is None and c.lab_frame_covariance is None for c in back)  # not kept
    np.testing.assert_allclose(back.project(p), rig.project(p), atol=1e-9)


def _set(doc, section, key, value):
    doc[section][key] = value
    return doc


def _delete(doc, section, key):
    del doc[section][key]
    return doc


@pytest.mark.parametrize(("edit", "match"), [
    (lambda d: _set(d, "cam_01", "focal", 3.0), r"Unknown key 'focal' in table \[cam_01\] of .*c\.toml"),
    (lambda d: _delete(d, "cam_01", "name"), r"Missing key 'name' in table \[cam_01\]"),
    (lambda d: _set(d, "cam_00", "rotation", [0.0, 0.1, 0.2, 0.3]),
     r"In table \[cam_00\] of .*: Expected `rotation` of camera `camera A` to have shape \(3,\)"),
    (lambda d: _set(d, "cam_00", "translation", [float("nan"), 0.0, 1.0]),
     r"In table \[cam_00\].*translation.*finite"),
    (lambda d: _set(d, "cam_02", "matrix", [[1.0, 0.0], [0.0, 1.0]]), r"\[cam_02\].*matrix.*\(3, 3\)"),
    (lambda d: _set(d, "cam_01", "name", "camera A"), r"unique camera names.*'camera A'"),
    (lambda d: _set(d, "cam_00", "fisheye", 0), "true or false"),
    (lambda d: _set(d, "cam_00", "distortion", [0.0] * 5), "Both 'distortion' and 'distortions'"),
    (lambda d: _set(d, "metadata", "units", "inch"), "units"),
    (lambda d: {"metadata": d["metadata"]}, "No camera tables"),
])
def test_bad_files_are_reported_with_key_table_and_file(tmp_path, edit, match):
    path = ring(3).save(tmp_path / "c.toml")
    path.write_text(tomli_w.dumps(edit(tomllib.loads(path.read_text()))))
    with pytest.raises(RigFileError, match=match):
        CameraRig.load(path)


def test_invalid_toml_is_reported(tmp_path):
    (tmp_path / "c.toml").write_text("[cam_00\nname = 1\n")
    with pytest.raises(RigFileError, match="not valid TOML"):
        CameraRig.load(tmp_path / "c.toml")


def test_missing_file_and_bad_format(tmp_path):
    with pytest.raises(RigFileError, match="Cannot read calibration file .*nope.toml"):
        CameraRig.load(tmp_path / "nope.toml")
    with pytest.raises(RigFileError, match="format"):
        ring(2).save(tmp_path / "c.toml", format="json")


def read_caliscope():
    folder = shared_data("caliscope_multicam") / "post_optimization"
    return folder, CameraRig.load(folder / "camera_array.toml")


def test_reads_the_real_caliscope_camera_array():
    folder, rig = read_caliscope()
    assert rig.names == ("cam_0", "cam_1", "cam_2", "cam_3")
    for camera in rig:
        assert camera.size == (1280, 720) and camera.distortion.shape == (5,)
        assert camera.matrix[0, 0] == pytest.approx(CALISCOPE_FX[camera.name], abs=0.005)
    doc = tomllib.loads((folder / "camera_array.toml").read_text())
    np.testing.assert_allclose(rig["cam_2"].rotation_matrix, doc["cameras"]["2"]["rotation"],
                               atol=1e-12)


def test_caliscope_projection_of_its_own_points_matches_its_readme():
    # README: projecting xyz_CHARUCO through camera_array.toml vs xy_CHARUCO gives RMS
    # cam0 1.25, cam1 2.05, cam2 1.79, cam3 1.45 px (x_cam = R x_world + t).
    folder, rig = read_caliscope()
    base = folder / "calibration" / "extrinsic" / "CHARUCO"
    with open(base / "xyz_CHARUCO.csv") as f:
        xyz = {(r["sync_index"], r["keypoint_id"]): [float(r[k]) for k in ("x_coord", "y_coord", "z_coord")]
               for r in csv.DictReader(f)}
    errors = {name: [] for name in rig.names}
    with open(base / "xy_CHARUCO.csv") as f:
        for r in csv.DictReader(f):
            key = (r["sync_index"], r["keypoint_id"])
            if key in xyz:
                camera = rig[f"cam_{r['cam_id']}"]
                px = camera.project(xyz[key])
                errors[camera.name].append(px - [float(r["img_loc_x"]), float(r["img_loc_y"])])
    rms = {n: float(np.sqrt(np.mean(np.sum(np.square(e), axis=1)))) for n, e in errors.items()}
    expected = {"cam_0": 1.25, "cam_1": 2.05, "cam_2": 1.79, "cam_3": 1.45}
    for name in rig.names:
        assert rms[name] == pytest.approx(expected[name], abs=0.01), rms  # README rounds to 0.01


def test_caliscope_round_trip_and_refusal_of_models_it_cannot_hold(tmp_path):
    _, rig = read_caliscope()
    path = rig.save(tmp_path / "camera_array.toml", format="caliscope")
    again = CameraRig.load(path)
    assert again.names == rig.names
    for a, b in zip(again, rig):
        np.testing.assert_allclose(a.rotation_matrix, b.rotation_matrix, atol=1e-14)
        np.testing.assert_array_equal(a.matrix, b.matrix)
        np.testing.assert_array_equal(a.translation, b.translation)
    before = path.read_text()
    with pytest.raises(RigFileError, match="5-coefficient pinhole"):
        ring(7).save(path, format="caliscope")
    assert path.read_text() == before              # a failed save leaves the old file


def test_caliscope_missing_extrinsics_and_ignored_cameras(tmp_path):
    _, rig = read_caliscope()
    path = rig.save(tmp_path / "camera_array.toml", format="caliscope")
    text = path.read_text().replace("ignore = false", "ignore = true", 1)
    path.write_text(text)
    with pytest.warns(UserWarning, match="ignore = true"):
        assert CameraRig.load(path).names == ("cam_1", "cam_2", "cam_3")
    doc = tomllib.loads(text)
    doc["cameras"]["0"]["ignore"] = False
    del doc["cameras"]["0"]["translation"]
    path.write_text(tomli_w.dumps(doc))
    with pytest.raises(RigFileError, match=r"Missing key 'translation' in table \[cameras.0\]"):
        CameraRig.from_caliscope(path)


def test_measured_pixel_noise_is_kept_as_an_extra_key(tmp_path):
    cams = ring(3)
    rig = CameraRig([cams[0].replace(pixel_noise=0.31), cams[1], cams[2].replace(pixel_noise=2.5)])
    path = rig.save(tmp_path / "calibration.toml")
    doc = tomllib.loads(path.read_text())
    assert doc["cam_00"]["pixel_noise"] == 0.31 and "pixel_noise" not in doc["cam_01"]
    back = CameraRig.load(path)
    assert back == rig and [c.pixel_noise for c in back] == [0.31, None, 2.5]
    doc["cam_01"]["pixel_noise"] = -0.1
    (tmp_path / "bad.toml").write_text(tomli_w.dumps(doc))
    with pytest.raises(RigFileError, match=r"\[cam_01\].*pixel_noise.*positive number"):
        CameraRig.load(tmp_path / "bad.toml")
