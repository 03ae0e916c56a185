"""``markerlab synth`` registration and a tiny run."""

import argparse
import tomllib

import pytest

from capture.app.cli_synth import add_synth_command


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


def test_bad_size_is_a_usage_error(capsys):
    with pytest.raises(SystemExit):
        _parser().parse_args(["synth", "out", "--size", "1280by720"])
    assert "WIDTHxHEIGHT" in capsys.readouterr().err
