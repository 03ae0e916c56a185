"""``markerlab synth`` registration and a tiny run."""

import argparse
import tomllib

import pytest

from capture.app.cli_synth import add_synth_command
from kinematics.validation import MarkerlabError


def _parser():
    parser = argparse.ArgumentParser(prog="markerlab")
    add_synth_command(parser.add_subparsers(dest="command"))
    return parser


def test_synth_options_and_run(tmp_path, capsys):
    args = _parser().parse_args(["synth", str(tmp_path / "s"), "--cameras", "2", "--frames", "2",
                                 "--static-frames", "1", "--calibration-frames", "1",
                                 "--size", "160x120", "--seed", "4", "--noise", "0", "--images",
                                 "--markers", "colour", "--processes", "1", "--quiet"])
    assert args.size == (160, 120) and args.markers == "colour" and args.images
    assert args.func(args) == 0
    doc = tomllib.loads((tmp_path / "s" / "session.toml").read_text())
    assert doc["markers"]["kind"] == "colour" and "RASI" in doc["markers"]["colours"]
    assert doc["synthetic"]["seed"] == 4 and doc["session"]["media"] == "images"


def test_synth_spheres(tmp_path):
    args = _parser().parse_args(["synth", str(tmp_path / "s"), "--cameras", "2", "--frames", "1",
                                 "--static-frames", "1", "--calibration-frames", "1", "--size", "160x120",
                                 "--images", "--markers", "spheres", "--colours", "3", "--processes", "1",
                                 "--quiet"])
    assert args.func(args) == 0
    m = tomllib.loads((tmp_path / "s" / "session.toml").read_text())["markers"]
    assert m["kind"] == "spheres" and set(m["colours"].values()) == {"red", "green", "blue"}
    args = _parser().parse_args(["synth", str(tmp_path / "r"), "--markers", "spheres", "--reflective",
                                 "--cluster-tags", "--frames", "1", "--static-frames", "1",
                                 "--calibration-frames", "1", "--size", "160x120", "--cameras", "2",
                                 "--images", "--processes", "1", "--quiet"])
    assert args.func(args) == 0
    m = tomllib.loads((tmp_path / "r" / "session.toml").read_text())["markers"]
    assert m["colours"] == "bright" and "RTH1" in m["ids"] and "RASI" not in m["ids"]
    args = _parser().parse_args(["synth", str(tmp_path / "x"), "--colours", "3", "--quiet"])
    with pytest.raises(MarkerlabError, match="colours"):
        args.func(args)


def test_bad_size_is_a_usage_error(capsys):
    with pytest.raises(SystemExit):
        _parser().parse_args(["synth", "out", "--size", "1280by720"])
    assert "WIDTHxHEIGHT" in capsys.readouterr().err


def test_synth_timing_and_image_options(tmp_path):
    """--time-offsets, --calibration-burst, --blur per camera, --motion-blur in ms and
    --jpeg-quality reach the session (its [synthetic] table records them)."""
    args = _parser().parse_args(["synth", str(tmp_path / "s"), "--cameras", "2", "--frames", "2",
                                 "--static-frames", "1", "--calibration-frames", "2",
                                 "--calibration-burst", "2", "--size", "160x120", "--noise", "0",
                                 "--time-offsets", "cam_01=-0.012", "--blur", "0.3,cam_01=1.2",
                                 "--motion-blur", "4", "--jpeg-quality", "85", "--images",
                                 "--processes", "1", "--quiet"])
    assert args.func(args) == 0
    doc = tomllib.loads((tmp_path / "s" / "session.toml").read_text())
    syn = doc["synthetic"]
    assert syn["time_offsets"] == {"cam_01": -0.012} and syn["calibration_burst"] == 2
    assert syn["blur"] == {"cam_00": 0.3, "cam_01": 1.2} and syn["jpeg_quality"] == 85
    assert syn["exposure"] == pytest.approx(0.004) and syn["motion_blur"] == 5
    assert doc["cameras"]["calibration_times"] == "calibration/times.csv"


@pytest.mark.parametrize("option, value", [("--time-offsets", "0.008"), ("--blur", "cam_01=soft")])
def test_bad_camera_values_are_usage_errors(option, value, capsys):
    with pytest.raises(SystemExit):
        _parser().parse_args(["synth", "out", option, value])
    assert "CAMERA=" in capsys.readouterr().err


def test_synth_plugingait(tmp_path):
    """--model plugingait: the Plug-in Gait marker set, its model and subject file in session.toml,
    and a session that loads with them."""
    from capture.app.session import load_session

    args = _parser().parse_args(["synth", str(tmp_path / "s"), "--cameras", "2", "--frames", "2",
                                 "--static-frames", "1", "--calibration-frames", "1", "--size", "160x120",
                                 "--images", "--model", "plugingait", "--processes", "1", "--quiet"])
    assert args.func(args) == 0
    session = load_session(tmp_path / "s")
    assert session.model.is_plugingait and session.subject_path == (tmp_path / "s" / "subject.toml").resolve()
    doc = tomllib.loads((tmp_path / "s" / "session.toml").read_text())
    assert "LTHI" in doc["markers"]["ids"] and "RTH1" not in doc["markers"]["ids"]
