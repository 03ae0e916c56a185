"""Plug-in Gait in the application: session.toml's [model] keys for it, and (below) the
``markerlab kinematics --model plugingait`` command on Vicon's own C3D files."""

from __future__ import annotations

import re

import pytest

from capture.app.session import SessionFileError, load_session
from kinematics import plugingait as pg
from tests.capture.app.sessions import VALID
from tests.capture.app.sessions import write_folder as _write

# --------------------------------------------------------------------------- session.toml [model]

_PIG = VALID.replace('file = "default"', 'file = "plugingait"\nsubject = "subject.toml"')


def _pig_session(tmp_path, text=_PIG, subject: str | None = None):
    folder = _write(tmp_path / "s", text)
    (folder / "subject.toml").write_text(pg.EXAMPLE_SUBJECT.read_text() if subject is None else subject)
    return folder


def test_plugingait_session_names_the_model_and_the_subject(tmp_path):
    s = load_session(_pig_session(tmp_path))
    assert s.model_file == "plugingait" and s.model.is_plugingait and s.model_path is None
    assert s.subject_path == (tmp_path / "s" / "subject.toml").resolve()
    assert s.clusters == []  # Plug-in Gait poses every segment from its landmarks
    default = load_session(_write(tmp_path / "d"))
    assert default.model_file == "default" and default.model.name == "lower_limb"
    assert default.subject_path is None and default.clusters  # the lower-limb model's plates


def test_model_file_path_is_resolved(tmp_path):
    folder = _write(tmp_path / "s", VALID.replace('file = "default"', 'file = "models/mine.toml"'))
    (folder / "models").mkdir()
    (folder / "models" / "mine.toml").write_text(pg.EXAMPLE_SUBJECT.read_text())
    s = load_session(folder)
    assert s.model_path == (folder / "models" / "mine.toml").resolve() and not s.model.is_shipped


@pytest.mark.parametrize("old, new, subject, key, words", [
    ('subject = "subject.toml"\n', "", None, "model.subject",
     "missing: the Plug-in Gait model needs the subject's measurements"),
    ('subject = "subject.toml"', 'subject = "visit3.toml"', None, "model.subject",
     "the subject file"),
    ('file = "plugingait"', 'file = "default"', None, "model.subject",
     "used by the Plug-in Gait model only"),
    ('file = "plugingait"', 'file = "plugin-gait"', None, "model.file",
     'write file = "default" or file = "plugingait"'),
    ("", "", "[subject]\nmarker_diameter_mm = 14\n[left]\nleg_length_mm = 900\n", "model.subject",
     "missing [left] knee_width_mm (knee width: distance between the femoral epicondyles)"),
    ("", "", pg.EXAMPLE_SUBJECT.read_text().replace("marker_diameter_mm = 14", "marker_diameter_mm = 0.014"),
     "model.subject",
     "marker_diameter (diameter of the reflective markers) = 0.014 mm is not plausible"),
    ('subject = "subject.toml"', "subject = 3", None, "model.subject", "expected a non-empty string"),
])
def test_model_mistakes_name_the_key_and_the_fix(tmp_path, old, new, subject, key, words):
    folder = _pig_session(tmp_path, _PIG.replace(old, new, 1), subject)
    with pytest.raises(SessionFileError) as err:
        load_session(folder)
    text = str(err.value)
    assert str(folder / "session.toml") in text
    assert re.search(rf"(^|\W){re.escape(key)}\W", text), text
    assert words in text and "Likely fix" in text, text
