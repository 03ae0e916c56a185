"""kinematics.registry: the shipped models by name, calibration and reload through one dispatch,
Plug-in Gait's subject from a file or a C3D PROCESSING group, and foreign marker sets named."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from capture.trajectories import MarkerTrajectories
from kinematics import plugingait as pg
from kinematics.model import (
    DEFAULT_MODEL,
    CalibratedModel,
    MissingMarkersError,
    ModelError,
    load_model,
)
from kinematics.registry import (
    SHIPPED_MODELS,
    ForeignMarkerSetError,
    choose_model,
    load_calibration,
    plugingait_subject,
)
from kinematics.validation import MarkerlabError
from tests.data import shared_data
from tests.kinematics._lower_limb_subject import subject as lower_limb_subject


@functools.cache
def _pig(name: str) -> MarkerTrajectories:
    return MarkerTrajectories.from_c3d(shared_data("plugingait_btk") / f"{name}.c3d")


def _processing(traj) -> dict:
    return traj.c3d_extras.parameters["PROCESSING"]


def _tag_set_static():
    """Three frames of markerlab's lower-limb marker set (tags, their corners, cluster plates)."""
    return lower_limb_subject(3, np.random.default_rng(3), angle_scale=2.0)[0]


def test_shipped_models_are_chosen_by_name(tmp_path):
    assert set(SHIPPED_MODELS) == {"default", "plugingait"}
    for spec in (None, "default"):
        choice = choose_model(spec)
        assert choice.path == DEFAULT_MODEL and not choice.is_plugingait and choice.is_shipped
        assert choice.name == "lower_limb"
        assert choice.model() == load_model()
    pig = choose_model("plugingait")
    assert pig.is_plugingait and pig.path is None and pig.name == "plugingait"
    assert set(pig.markers()) == set(pg.MARKERS) - {"SACR"}
    with pytest.raises(ModelError, match="not defined by a model file"):
        pig.model()
    own = tmp_path / "mine.toml"
    own.write_text(DEFAULT_MODEL.read_text())
    assert choose_model(own).path == own and not choose_model(str(own)).is_shipped


@pytest.mark.parametrize("spec, words", [("plugin_gait", "does not exist"), (".", "is a folder")])
def test_unknown_model_names_the_shipped_ones(spec, words):
    with pytest.raises(ModelError, match=rf"{words}.*models markerlab ships: 'default', 'plugingait'"):
        choose_model(spec)


def test_plugingait_calibrates_as_the_model_does_and_reloads(tmp_path):
    """The dispatch calibrates Plug-in Gait exactly as kinematics.plugingait.calibrate does; the
    saved calibration comes back through load_calibration as a CalibratedPlugInGait."""
    static, motion = _pig("PiG_Calibration3_FF"), _pig("PiG_Motion3_FF")
    subject = plugingait_subject(processing=_processing(static), marker_diameter=0.014, flat_foot=True)
    cal = choose_model("plugingait").calibrate(static, subject=subject)
    direct = pg.calibrate(static, pg.subject_from_c3d(_processing(static), marker_diameter=0.014,
                                                      flat_foot=True))
    assert cal.static_parameters() == direct.static_parameters()
    again = load_calibration(cal.save(tmp_path / "model_calibration.toml"))
    assert isinstance(again, pg.CalibratedPlugInGait)
    a, b = cal.angle_table(cal.skeletal_poses(motion)), again.angle_table(again.skeletal_poses(motion))
    for col in a:
        np.testing.assert_allclose(b[col], a[col], atol=1e-9, equal_nan=True)  # float round trip


def test_default_model_calibration_reloads_as_a_calibrated_model(tmp_path):
    static = _tag_set_static()
    cal = choose_model().calibrate(static)
    again = load_calibration(cal.save(tmp_path / "model_calibration.toml"))
    assert isinstance(again, CalibratedModel) and again.name == "lower_limb"
    for seg, T in cal.offsets.items():
        np.testing.assert_allclose(again.offsets[seg], T, atol=1e-15)


def test_unreadable_calibration_is_a_model_error(tmp_path):
    path = tmp_path / "model_calibration.toml"
    path.write_text("[calibration\n")
    with pytest.raises(ModelError, match="not valid TOML"):
        load_calibration(path)
    path.write_text('[calibration]\nmodel = "plugingait"\nformat = 7\n')
    with pytest.raises(ModelError, match="not a Plug-in Gait calibration"):
        load_calibration(path)


def test_subject_options_belong_to_plugingait():
    static = _pig("PiG_Calibration3_FF")
    with pytest.raises(pg.MissingMeasurementError, match=r"needs the subject's measurements.*--subject FILE"):
        choose_model("plugingait").calibrate(static)
    subject = plugingait_subject(processing=_processing(static))
    with pytest.raises(MarkerlabError, match="used by the Plug-in Gait model only"):
        choose_model("default").calibrate(_tag_set_static(), subject=subject)


def test_subject_from_processing_or_file(tmp_path):
    static = _pig("PiG_Calibration3_FF")
    s = plugingait_subject(processing=_processing(static), marker_diameter=0.016, flat_foot=(True, False))
    assert s.marker_diameter == 0.016 and s.left.flat_foot and not s.right.flat_foot
    assert s.left.leg_length == pytest.approx(0.920)  # LLegLength 920 mm in the file
    plain = plugingait_subject(processing=_processing(static))
    assert plain.marker_diameter == 0.014 and not plain.left.flat_foot  # Vicon's defaults
    assert plugingait_subject(subject_file=pg.EXAMPLE_SUBJECT) == pg.load_subject(pg.EXAMPLE_SUBJECT)
    with pytest.raises(pg.SubjectFileError, match=r"a marker diameter \(--marker-diameter\) given besides "
                                                  r"the subject file .*marker_diameter_mm"):
        plugingait_subject(subject_file=pg.EXAMPLE_SUBJECT, marker_diameter=0.014)


def test_missing_subject_measurements_are_named():
    with pytest.raises(pg.MissingMeasurementError, match=r"static\.csv carries no Plug-in Gait subject "
                                                         r"measurements.*--subject FILE"):
        plugingait_subject(processing=None, source="static.csv")
    zeros = _processing(_pig("PiG_Calibration-FlatFoot-One"))  # Vicon left them at 0
    with pytest.raises(pg.MissingMeasurementError,
                       match=r"LLegLength \(left leg length.*RAnkleWidth.*--subject FILE"):
        plugingait_subject(processing=zeros, source="PiG_Calibration-FlatFoot-One.c3d")


def test_plugingait_file_with_the_default_model_suggests_plugingait():
    """Issue 14: a Vicon Plug-in Gait static with the default model names the marker set, not the
    missing landmarks only."""
    static = _pig("PiG_Calibration3_FF")
    with pytest.raises(ForeignMarkerSetError) as err:
        choose_model("default").calibrate(static, where="static file PiG_Calibration3_FF.c3d")
    text = str(err.value)
    assert text.startswith("static file PiG_Calibration3_FF.c3d was recorded with another marker set than "
                           "markerlab's lower-limb model")
    assert "it has 8 of the model's 35 markers" in text and "lacks RLFE, RMFE" in text
    assert "The file's labels: LASI, RASI, LPSI, RPSI, LTHI, LKNE, LTIB, LANK," in text
    assert "(54 labels in all)" in text
    assert "Vicon Plug-in Gait's marker set (LTHI, LKNE, LTIB, LANK" in text
    assert "--model plugingait" in text and "docs/plugingait.md" in text
    assert "record the static trial" not in text
    assert isinstance(err.value, MissingMarkersError)  # callers catching the old error still do


def test_tag_set_file_with_plugingait_suggests_the_default_model():
    with pytest.raises(ForeignMarkerSetError,
                       match=r"another marker set than the Plug-in Gait model expects: it has 8 of the "
                             r"model's 16 markers .* and lacks LTHI, LKNE, LTIB, LANK.*The file's labels: "
                             r".*markerlab's lower-limb marker set \(RLFE, RMFE, LLFE, .*leave out --model.*"
                             r"docs/markers.md"):
        choose_model("plugingait").calibrate(_tag_set_static(), subject=pg.load_subject(pg.EXAMPLE_SUBJECT))


def test_unknown_marker_set_is_named_without_a_suggestion():
    rng = np.random.default_rng(0)
    markers = {f"M{k:02d}": rng.normal(size=(4, 3)) for k in range(12)} | {"LASI": rng.normal(size=(4, 3))}
    with pytest.raises(ForeignMarkerSetError,
                       match=r"has 1 of the model's 35 markers \(LASI\).*The file's labels: M00, M01.*Likely "
                             r"fix: a model file for this marker set") as err:
        choose_model().calibrate(markers)
    assert "--model plugingait" not in str(err.value)


def test_a_few_missing_markers_are_not_a_foreign_set():
    """A static trial of the right marker set that lacks two landmarks gets the usual message."""
    static = dict(_tag_set_static())
    del static["RMFE"], static["LLMA"]
    with pytest.raises(MissingMarkersError, match=r"^the static trial: The static trial lacks landmarks "
                                                  r"RMFE, LLMA") as err:
        choose_model().calibrate(static)
    assert not isinstance(err.value, ForeignMarkerSetError)
    pig = _pig("PiG_Calibration3_FF").as_dict()
    del pig["LTIB"]
    with pytest.raises(MissingMarkersError, match=r"LTIB \(left tibial wand") as err:
        choose_model("plugingait").calibrate(pig, subject=plugingait_subject(processing=_processing(
            _pig("PiG_Calibration3_FF"))))
    assert not isinstance(err.value, ForeignMarkerSetError)
