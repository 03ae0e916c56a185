"""report.html says when the last run failed, and why, and names no path of the machine."""

import json

import pytest

from capture.app.cli import main
from capture.app.pipeline import run_session
from capture.app.session import load_session
from kinematics.validation import MarkerlabError
from tests.capture.app.sessions import VALID, write_folder


def test_a_failed_run_is_recorded_and_shown(tmp_path, capsys):
    folder = write_folder(tmp_path / "s", VALID)  # placeholder videos: the checks before work stop
    assert main(["run", str(folder), "--quiet"]) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    run = json.loads((folder / "output" / "last_run.json").read_text())
    assert run["status"] == "failed" and run["step"] == "check" and run["command"] == "markerlab run"
    assert run["error"] and run["error"] in error
    page = (folder / "output" / "report.html").read_text()
    assert "The last run (markerlab run," in page and "failed</b> in step <b>check</b>" in page
    assert str(tmp_path) not in page and str(folder.resolve()) not in page


def test_a_run_that_finishes_clears_the_banner(tmp_path, monkeypatch):
    folder = write_folder(tmp_path / "s", VALID)
    session = load_session(folder)
    with pytest.raises(MarkerlabError):
        run_session(session, only="calibrate", progress=False)
    assert json.loads((session.output / "last_run.json").read_text())["status"] == "failed"
    import capture.app.pipeline as pipeline

    monkeypatch.setattr(pipeline, "_run_steps", lambda *a, **k: None)  # nothing to do, no error
    run_session(session, only="calibrate", progress=False)
    assert json.loads((session.output / "last_run.json").read_text())["status"] == "ok"
    assert "The last run" not in (session.output / "report.html").read_text()
