"""Segment membership from the model, and the labelling template files."""

import numpy as np
import pytest

from capture.marker_template import LabellingTemplate, TemplateError, segment_markers
from kinematics.model import load_model

MODEL = load_model()


def test_segments_of_the_default_model():
    """docs/markers.md: clusters on their segments, landmarks on the segment whose frame uses them."""
    assert segment_markers(MODEL) == {
        "pelvis": ("SAC1", "SAC2", "SAC3", "LASI", "RASI", "LPSI", "RPSI"),
        "thigh_r": ("RTH1", "RTH2", "RTH3", "RLFE", "RMFE"),
        "thigh_l": ("LTH1", "LTH2", "LTH3", "LLFE", "LMFE"),
        "shank_r": ("RSH1", "RSH2", "RSH3", "RLMA", "RMMA"),
        "shank_l": ("LSH1", "LSH2", "LSH3", "LLMA", "LMMA"),
        "foot_r": ("RHEE", "RTOE", "RMT5", "RMT1"),
        "foot_l": ("LHEE", "LTOE", "LMT5", "LMT1"),
    }
    every = [m for v in segment_markers(MODEL).values() for m in v]
    assert len(every) == len(set(every)) == len(set(MODEL.landmarks) | set(MODEL.cluster_markers))
    with pytest.raises(TemplateError, match="segment 'arm'"):
        segment_markers(MODEL, {"RGTR": "arm"})


def test_default_template():
    t = LabellingTemplate.for_model(MODEL)
    by_seg = t.markers_by_segment(MODEL)
    assert by_seg["thigh_r"][-1] == "RGTR" and "LGTR" in by_seg["thigh_l"]
    assert len(t.labels) == 37 and t.height == 1.75
    p = dict(zip(t.labels, t.positions))
    assert p["LASI"][1] > 0 > p["RASI"][1]                 # y to the subject's left
    assert p["RTOE"][0] > p["RHEE"][0]                     # x forward
    assert p["SAC2"][2] > p["RLFE"][2] > p["RLMA"][2] > 0  # z up from the floor
    np.testing.assert_allclose(p["LASI"] * [1, -1, 1], p["RASI"], atol=1e-9)


def test_template_files_errors(tmp_path):
    bad = tmp_path / "m_template.toml"
    bad.write_text("[template]\nheight = 175\n[markers]\nRASI = [0, 0, 1]\n")
    with pytest.raises(TemplateError, match="height in metres"):
        LabellingTemplate.load(bad)
    bad.write_text("[markers]\nRASI = [0, 0]\n")
    with pytest.raises(TemplateError, match=r"markers.RASI should be \[x, y, z\]"):
        LabellingTemplate.load(bad)
    bad.write_text("[template]\nname = 'x'\n")
    with pytest.raises(TemplateError, match=r"no \[markers\] table"):
        LabellingTemplate.load(bad)
    model_file = tmp_path / "other.toml"
    model_file.write_text((MODEL.source and open(MODEL.source).read()) or "")
    with pytest.raises(TemplateError, match="other_template.toml. Likely fix"):
        LabellingTemplate.for_model(load_model(model_file))
