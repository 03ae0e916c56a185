"""Right elbow angles of the kineticstoolkit wheelchair-racing data (real upper-limb capture).

The reference ``ktk_racing_full_elbowR_ZXY_deg.csv`` is what kineticstoolkit 0.17.0 computes
from ``kinematics_racing_full.c3d`` with the ISB arm and forearm frames (README of the data
folder): arm origin AcromionR, y from the epicondyles' midpoint to AcromionR, z in the plane
of LateralEpicondyleR - MedialEpicondyleR; forearm origin UlnarStyloidR, y from UlnarStyloidR
to the epicondyles' midpoint, z in the plane of RadialStyloidR - UlnarStyloidR; angles = body
Z-X-Y of the forearm in the arm. We write the same frames as a markerlab model file.

CAST: the propulsion trial has clusters only. The static trial of the data set holds the
clusters and LateralEpicondyleR but none of the other landmarks (AcromionR, MedialEpicondyleR,
UlnarStyloidR, RadialStyloidR), so it cannot calibrate the ISB frames; the full trial, which has
landmarks and clusters together, serves as the calibration trial instead.
"""

import numpy as np
import pytest

from capture.trajectories import MarkerTrajectories
from kinematics.model import MissingMarkersError, load_model
from tests.data import shared_data

MODEL = """
[model]
name = "ktk_right_elbow"

[points.ElbowCentreR]
midpoint = ["LateralEpicondyleR", "MedialEpicondyleR"]

[segments.arm_r]
method = "isb"
origin = "AcromionR"
axis = { y = ["ElbowCentreR", "AcromionR"] }
plane = { z = ["MedialEpicondyleR", "LateralEpicondyleR"] }
cluster = ["ArmR1", "ArmR2", "ArmR3"]

[segments.forearm_r]
method = "isb"
origin = "UlnarStyloidR"
axis = { y = ["UlnarStyloidR", "ElbowCentreR"] }
plane = { z = ["UlnarStyloidR", "RadialStyloidR"] }
cluster = ["ForearmR1", "ForearmR2", "ForearmR3"]

[joints.elbow_r]
proximal = "arm_r"
distal = "forearm_r"
sequence = "ZXY"
convention = "body"
angles = ["flexion", "carrying", "pronation"]
"""

# The reference is an independent double-precision implementation of the same definitions:
# agreement is limited by the CSV's 19 significant digits, far below the 0.01 deg asked.
ATOL_KTK_DEG = 0.01


def _wrapped(d):
    return (d + 180.0) % 360.0 - 180.0


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = shared_data("kineticstoolkit_racing")
    path = tmp_path_factory.mktemp("ktk") / "elbow.toml"
    path.write_text(MODEL)
    return {
        "model": load_model(path),
        "full": MarkerTrajectories.from_c3d(root / "kinematics_racing_full.c3d"),
        "static": MarkerTrajectories.from_c3d(root / "kinematics_racing_static.c3d"),
        "propulsion": MarkerTrajectories.from_c3d(root / "kinematics_racing_propulsion.c3d"),
        "reference": np.loadtxt(root / "ktk_racing_full_elbowR_ZXY_deg.csv", delimiter=",", skiprows=1),
    }


@pytest.fixture(scope="module")
def landmark_angles(data):
    poses = data["model"].skeletal_poses(data["full"].as_dict())
    return data["model"].joint_angles(poses, degrees=True)["elbow_r"]


def test_elbow_angles_match_kineticstoolkit(data, landmark_angles):
    ref = data["reference"]
    np.testing.assert_allclose(ref[:, 0], data["full"].times, atol=1e-9)   # same frames
    valid = np.isfinite(landmark_angles).all(axis=1)
    np.testing.assert_array_equal(valid, np.isfinite(ref[:, 1:]).all(axis=1))
    assert valid.sum() == 700        # every frame of this trial has all landmarks
    err = np.abs(_wrapped(landmark_angles[valid] - ref[valid, 1:]))
    assert err.max() < ATOL_KTK_DEG, err.max()
    # The reference moves a lot: a wrong axis or sign could not hide in it.
    assert np.ptp(ref[:, 1]) > 90 and np.ptp(ref[:, 2]) > 40 and np.ptp(ref[:, 3]) > 40


def test_static_trial_cannot_calibrate_isb_frames_and_says_why(data):
    with pytest.raises(MissingMarkersError, match="lacks landmarks MedialEpicondyleR, AcromionR, "
                                                  "UlnarStyloidR, RadialStyloidR"):
        data["model"].calibrate(data["static"].as_dict())
    # Its clusters are the same rigid plates as in the other trials (inter-marker distances).
    for c in ("ArmR", "ForearmR"):
        for a, b in ((1, 2), (1, 3), (2, 3)):
            d = [np.nanmedian(np.linalg.norm(t[f"{c}{a}"] - t[f"{c}{b}"], axis=1))
                 for t in (data["static"], data["full"], data["propulsion"])]
            np.testing.assert_allclose(d, d[0], atol=0.5e-3)   # 0.5 mm: marker reconstruction noise


def test_cast_propulsion_gives_plausible_angles(data, landmark_angles):
    model = data["model"]
    # LateralEpicondyleR is a real skin marker that moves ~8 mm (std) relative to the arm
    # cluster, so the offset is not constant over this moving trial: static_offset says so.
    with pytest.warns(RuntimeWarning, match="static offset varies"):
        cal = model.calibrate(data["full"].as_dict())
    prop = data["propulsion"].as_dict()
    assert "MedialEpicondyleR" not in prop and "AcromionR" not in prop
    poses = cal.skeletal_poses(prop)   # landmark frames incomplete: clusters + offsets
    angles = cal.joint_angles(poses, degrees=True)["elbow_r"]
    clusters_seen = np.isfinite(np.stack([prop[f"{c}{k}"] for c in ("ArmR", "ForearmR")
                                          for k in (1, 2, 3)], axis=1)).all(axis=(1, 2))
    finite = np.isfinite(angles).all(axis=1)
    np.testing.assert_array_equal(finite, clusters_seen)
    assert finite.mean() > 0.95
    # Propulsion and full trial share the same cluster samples: identical CAST angles.
    full_cast = cal.joint_angles(cal.skeletal_poses(data["full"].as_dict(), source="clusters"),
                                 degrees=True)["elbow_r"]
    np.testing.assert_allclose(full_cast[finite], angles[finite], atol=1e-9)
    # Plausible: anatomical flexion range, and close to the landmark-based angles. The bound is
    # set by the lateral epicondyle's skin motion (~8 mm on an 81 mm epicondyle span, i.e. up to
    # ~6 deg of arm-frame tilt), which CAST, holding the landmark fixed in the cluster, removes.
    assert -15 < angles[finite, 0].min() and angles[finite, 0].max() < 160
    d = _wrapped(angles[finite] - landmark_angles[finite])
    rms = np.sqrt(np.mean(d ** 2, axis=0))
    assert rms[0] < 4.0 and rms[1] < 7.0 and rms[2] < 7.0, rms
    assert np.abs(d).max() < 20.0
    # The shapes of the curves agree: correlation of each angle with its landmark-based value
    # (measured: flexion 0.998, carrying 0.987, pronation 0.939).
    for k in range(3):
        assert np.corrcoef(angles[finite, k], landmark_angles[finite, k])[0, 1] > 0.9
