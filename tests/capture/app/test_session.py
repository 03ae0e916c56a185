"""session.toml loading: a valid file, and every kind of mistake named with its key, file and fix."""

import re

import pytest

from calibration.boards import CharucoBoard
from capture.app.session import (
    Processing,
    SessionFileError,
    colour_range,
    load_session,
    session_document,
    write_session,
)
from tests.capture.app.sessions import CAMERAS, VALID
from tests.capture.app.sessions import write_folder as _write


def test_valid_session_is_read_with_paths_boards_and_markers(tmp_path):
    s = load_session(_write(tmp_path / "s"))
    assert s.name == "lab" and s.rate == 100.0
    assert s.cameras == CAMERAS
    assert s.calibration_board == CharucoBoard((8, 6), 0.075, 0.056, "DICT_5X5_100")
    assert s.floor_board.squares == (10, 7)
    assert s.marker_set == {"RASI": 0, "LASI": 1} and s.colours == {}
    assert list(s.trials) == ["static", "walk"] and s.static_trial == "static"
    assert s.trial_sources("walk")["cam_1"] == (tmp_path / "s" / "trials/walk/cam_1.mp4").resolve()
    assert s.calibration_sources()["cam_2"].is_dir()
    assert s.output == (tmp_path / "s").resolve() / "output"
    assert s.model_path is None and s.truth is None
    assert s.landmarks["static"] == ("RASI", "LASI") and s.landmarks["walk"] == ()
    assert s.processing == Processing()


def test_written_session_reads_back_as_the_hand_written_file(tmp_path):
    """session_document + write_session give the file VALID spells out by hand (compared as
    parsed by load_session); the write is atomic and leaves no temporary file."""
    by_hand = load_session(_write(tmp_path / "by_hand"))
    folder = _write(tmp_path / "written", media=True)
    (folder / "session.toml").unlink()
    videos = {t: {c: f"trials/{t}/{c}.mp4" for c in CAMERAS} for t in ("static", "walk")}
    doc = session_document(
        name="lab", frame_rate=100, cameras=CAMERAS,
        calibration={"cam_0": "calibration/cam_0.mp4", "cam_1": "calibration/cam_1.mp4",
                     "cam_2": "calibration/cam_2"},
        floor={c: f"floor/{c}.png" for c in CAMERAS},
        calibration_board={"squares": [8, 6], "square_length": 0.075, "marker_length": 0.056,
                           "dictionary": "DICT_5X5_100"},
        floor_board={"squares": [10, 7], "square_length": 0.12, "marker_length": 0.09,
                     "dictionary": "DICT_5X5_100", "inverted": False, "legacy": False},
        markers={"kind": "aruco", "dictionary": "DICT_4X4_50", "tag_size": 0.055,
                 "ids": {"RASI": 0, "LASI": 1}},
        trials={"static": {"videos": videos["static"], "landmarks": ["RASI", "LASI"], "frames": 5,
                           "static": True},
                "walk": {"static": False, "videos": videos["walk"]}},
        static_trial="static")
    assert write_session(folder, doc) == folder / "session.toml"
    written = load_session(folder)
    assert written.document == by_hand.document
    assert list(doc["trials"]["static"]) == ["static", "frames", "videos", "landmarks"]  # schema order
    assert (written.cameras, written.trials.keys()) == (by_hand.cameras, by_hand.trials.keys())
    assert sorted(p.name for p in folder.iterdir()) == ["calibration", "floor", "session.toml", "trials"]


def test_session_toml_path_or_folder(tmp_path):
    folder = _write(tmp_path / "s")
    assert load_session(folder / "session.toml").root == load_session(folder).root


def test_missing_folder_and_missing_file(tmp_path):
    with pytest.raises(SessionFileError, match="does not exist"):
        load_session(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SessionFileError, match=r"No session\.toml in .*empty.*Likely fix"):
        load_session(tmp_path / "empty")


def test_invalid_toml_names_the_file(tmp_path):
    folder = _write(tmp_path / "s", VALID.replace('name = "lab"', 'name = lab'))
    with pytest.raises(SessionFileError, match=r"session\.toml is not valid TOML"):
        load_session(folder)


def test_notepad_files_are_read_and_binary_files_named(tmp_path):
    """Windows Notepad saves UTF-8 with a byte-order mark and CRLF line ends: read as the plain
    file. A file that is not UTF-8 text gets one error saying so, not a decoding traceback."""
    plain = load_session(_write(tmp_path / "plain"))
    folder = _write(tmp_path / "notepad")
    (folder / "session.toml").write_bytes(b"\xef\xbb\xbf" + VALID.replace("\n", "\r\n").encode("utf-8"))
    notepad = load_session(folder)
    assert notepad.document == plain.document and notepad.cameras == plain.cameras
    (folder / "session.toml").write_bytes(b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR")  # an image given by mistake
    with pytest.raises(SessionFileError, match=r"session\.toml: expected the session file as UTF-8 text "
                                               r"\(TOML\), got binary data.*Likely fix: check the path"):
        load_session(folder)
    (folder / "session.toml").write_bytes(VALID.replace('"lab"', '"Labor Müller"').encode("cp1252"))
    with pytest.raises(SessionFileError, match=r"got the byte 0xFC at line 5, column 16, which is not UTF-8"):
        load_session(folder)


@pytest.mark.parametrize("old, new, key, words", [
    ('frame_rate = 100.0', 'frame_rate = 100.0\nframerate = 3', "session.framerate", "unknown key"),
    ('[model]', '[modle]', "modle", "unknown key"),
    ('frame_rate = 100.0', 'frame_rate = "fast"', "session.frame_rate", "expected a number"),
    ('frame_rate = 100.0', 'frame_rate = -5.0', "session.frame_rate", "positive"),
    ('format = 1', 'format = 2', "session.format", "reads format 1"),
    ('static_trial = "static"', 'static_trial = "standing"', "static_trial", "not one of the trials"),
    ('static = true', 'static = false', "trials.static.static", "is false"),
    ('kind = "aruco"', 'kind = "paint"', "markers.kind", "not one of"),
    ('dictionary = "DICT_4X4_50"', 'dictionary = "DICT_9X9_1"', "markers.dictionary", "not an OpenCV"),
    ('LASI = 1', 'LASI = 0', "markers.ids", "more than one label"),
    ('LASI = 1', 'LASI = 77', "markers.ids.LASI", "tag id 77 is not in DICT_4X4_50, whose ids are 0..49"),
    ('static_trial = "static"', 'static_trial = "static"\nexclude_cameras = ["cam_7"]', "exclude_cameras",
     "'cam_7' is not a camera"),
    ('static_trial = "static"', 'static_trial = "static"\nexclude_cameras = ["cam_0", "cam_2"]',
     "exclude_cameras", "leaves 1 camera(s)"),
    ('static_trial = "static"', 'static_trial = "static"\nexclude_cameras = "cam_0"', "exclude_cameras",
     "expected a list of names"),
    ('squares = [8, 6]', 'squares = [8]', "calibration_board.squares", "two whole numbers"),
    ('type = "charuco"', 'type = "chessboard"', "calibration_board.type", "not one of 'charuco'"),
    ('marker_length = 0.056', 'marker_length = 0.08', "calibration_board", "less than"),
    ('cam_2 = "floor/cam_2.png"', '', "cameras.floor.cam_2", "missing"),
    ('file = "default"', 'file = "models/mine.toml"', "model.file", "does not exist"),
    ('names = ["cam_0", "cam_1", "cam_2"]', 'names = ["cam_0", "cam_0"]', "cameras.names", "more than once"),
])
def test_mistakes_name_the_key_the_file_and_the_fix(tmp_path, old, new, key, words):
    assert old in VALID
    folder = _write(tmp_path / "s", VALID.replace(old, new, 1))
    with pytest.raises(SessionFileError) as err:
        load_session(folder)
    text = str(err.value)
    assert str(folder / "session.toml") in text
    assert re.search(rf"(^|\W){re.escape(key)}\W", text), text
    assert words in text and "Likely fix" in text


def test_missing_table(tmp_path):
    text = VALID[:VALID.index("[markers]")] + VALID[VALID.index("[trials.static]"):]
    with pytest.raises(SessionFileError, match=r"markers: missing\..*Likely fix: add markers"):
        load_session(_write(tmp_path / "s", text))


def test_missing_video_is_named_when_used(tmp_path):
    folder = _write(tmp_path / "s")
    (folder / "trials/walk/cam_1.mp4").unlink()
    s = load_session(folder)
    s.trial_sources("static")  # the other trial is complete
    with pytest.raises(SessionFileError, match=r"trials\.walk\.videos\.cam_1.*video of trial 'walk'.*cam_1\.mp4 "
                                               r"does not exist.*Likely fix"):
        s.trial_sources("walk")
    with pytest.raises(SessionFileError, match=r"No trial 'run'.*static, walk"):
        s.trial_sources("run")


def test_colour_markers(tmp_path):
    text = VALID.replace('kind = "aruco"', 'kind = "colour"').replace(
        "[trials.static]\n", "[markers.colours]\nRGTR = [255, 0, 0]\nLGTR = [0, 255, 64]\n\n[trials.static]\n")
    s = load_session(_write(tmp_path / "s", text))
    assert list(s.colours) == ["RGTR", "LGTR"]
    red = s.colours["RGTR"]
    assert red.hue[0] > red.hue[1]  # wraps through 0
    bad = text.replace("LGTR = [0, 255, 64]", "LGTR = [0, 300, 64]")
    with pytest.raises(SessionFileError, match=r"markers\.colours\.LGTR.*0\.\.255"):
        load_session(_write(tmp_path / "t", bad))
    clash = text.replace("LGTR = [0, 255, 64]", "LASI = [0, 255, 64]")
    with pytest.raises(SessionFileError, match=r"markers\.colours\.LASI.*both a tag"):
        load_session(_write(tmp_path / "u", clash))
    aruco = text.replace('kind = "colour"', 'kind = "aruco"')
    with pytest.raises(SessionFileError, match=r"markers\.colours: given, but markers\.kind is 'aruco'"):
        load_session(_write(tmp_path / "v", aruco))


def test_colour_range_contains_its_colour():
    import cv2
    import numpy as np

    rng = np.random.default_rng(3)
    for rgb in rng.integers(0, 256, size=(20, 3)):
        rgb[rng.integers(3)] = 255  # a saturated printable colour
        rgb[rng.integers(3)] = 0
        hsv = cv2.cvtColor(np.uint8([[rgb[::-1]]]), cv2.COLOR_BGR2HSV)
        assert colour_range(rgb).mask(hsv)[0, 0] == 255, rgb


def test_processing_changes(tmp_path):
    s = load_session(_write(tmp_path / "s")).with_processing(cutoff=None, max_gap=4)
    assert s.processing.cutoff is None and s.processing.max_gap == 4
    with pytest.raises(TypeError):
        s.with_processing(cut_off=3)


def test_tag_sizes_per_label(tmp_path):
    text = VALID.replace("[trials.static]\n", "[markers.tag_sizes]\nRASI = 0.04\n\n[trials.static]\n")
    load_session(_write(tmp_path / "s", text))
    with pytest.raises(SessionFileError, match=r"markers\.tag_sizes\.RGTR.*not a tag of \[markers\.ids\]"):
        load_session(_write(tmp_path / "t", text.replace("RASI = 0.04", "RGTR = 0.04")))
    with pytest.raises(SessionFileError, match=r"markers\.tag_sizes\.RASI"):
        load_session(_write(tmp_path / "u", text.replace("RASI = 0.04", "RASI = -0.04")))


def test_markers_worn_per_trial(tmp_path):
    text = VALID.replace('landmarks = ["RASI", "LASI"]', 'landmarks = ["RASI", "LASI"]').replace(
        "[trials.walk]\nstatic = false\n", '[trials.walk]\nstatic = false\nlandmarks = ["RASI"]\n')
    s = load_session(_write(tmp_path / "s", text))
    assert s.worn(s.marker_set, "static") == {"RASI": 0, "LASI": 1}
    assert s.worn(s.marker_set, "walk") == {"RASI": 0}       # LASI taken off after the static trial
    plain = load_session(_write(tmp_path / "t"))             # walk declares no landmarks: all worn
    assert plain.worn(plain.marker_set, "walk") == {"RASI": 0, "LASI": 1}


SPHERES = VALID.replace('''[markers]
kind = "aruco"
dictionary = "DICT_4X4_50"
tag_size = 0.055

[markers.ids]
RASI = 0
LASI = 1
''', '''[markers]
kind = "spheres"
sphere_diameter = 0.014
colours = "white"
''')


def test_identical_spheres(tmp_path):
    """kind = "spheres": a diameter and the spheres' colour groups, one for all or per label
    (names or a paint's [r, g, b]); tags may be mixed in; a labelled static frame and the
    direction the subject faces may be given."""
    from capture.blobs import SPHERE_COLOURS

    assert SPHERES != VALID
    s = load_session(_write(tmp_path / "s", SPHERES))
    assert s.marker_kind == "spheres" and s.marker_set == {} and s.dictionary is None
    sp = s.spheres
    assert sp.diameter == 0.014 and sp.colour == "white" and sp.ranges == {"white": SPHERE_COLOURS["white"]}
    assert sp.groups_of(["RASI", "LTH1"]) == {"RASI": "white", "LTH1": "white"}
    assert sp.hand_labels is None and sp.facing is None
    groups = SPHERES.replace('colours = "white"\n', 'facing = [0.0, -1.0]\nhand_labels = "static.c3d"\n'
                             '\n[markers.colours]\nRASI = "red"\nLASI = [0, 40, 255]\nSAC1 = "red"\n')
    folder = _write(tmp_path / "g", groups)
    (folder / "static.c3d").write_bytes(b"x")
    sp = load_session(folder).spheres
    assert sp.colour is None and sp.groups == ("red", "rgb(0, 40, 255)")
    assert sp.groups_of(["RASI", "LASI", "RTH1"]) == {"RASI": "red", "LASI": "rgb(0, 40, 255)"}
    assert sp.hand_labels == (folder / "static.c3d").resolve() and sp.facing == (0.0, -1.0)
    mixed = SPHERES.replace('colours = "white"\n', 'colours = "white"\ndictionary = "DICT_4X4_50"\n'
                            '\n[markers.ids]\nRTH1 = 3\n')
    s = load_session(_write(tmp_path / "m", mixed))
    assert s.marker_set == {"RTH1": 3} and s.dictionary == "DICT_4X4_50"


@pytest.mark.parametrize("old, new, key, words", [
    ('sphere_diameter = 0.014\n', '', "markers.sphere_diameter", "missing"),
    ('sphere_diameter = 0.014', 'sphere_diameter = 14', "markers.sphere_diameter", "millimetres"),
    ('colours = "white"\n', '', "markers.colours", 'colours = "white"'),
    ('colours = "white"', 'colours = "mauve"', "markers.colours", "bright"),
    ('colours = "white"', 'colours = [200, 200, 200]', "markers.colours", "too grey"),
    ('colours = "white"', 'colours = "white"\ntag_size = 0.05', "markers.tag_size", "no tags"),
    ('colours = "white"', 'colours = "white"\nids = { RASI = 1 }', "markers.dictionary", "missing"),
    ('colours = "white"', 'colours = "white"\nhand_labels = "nope.c3d"', "markers.hand_labels", "does not exist"),
    ('colours = "white"', 'colours = "white"\nfacing = [0, 0]', "markers.facing", "no direction"),
    ('colours = "white"', 'colours = "white"\nfacing = [1]', "markers.facing", "2 numbers"),
    ('file = "default"', 'file = "plugingait"', "model.file", "labelling"),
])
def test_sphere_mistakes_name_the_key(tmp_path, old, new, key, words):
    text = SPHERES.replace(old, new)
    assert text != SPHERES
    with pytest.raises(SessionFileError) as err:
        load_session(_write(tmp_path / "s", text))
    assert key in str(err.value) and words in str(err.value), str(err.value)


def test_sphere_keys_belong_to_sphere_sessions(tmp_path):
    text = VALID.replace('tag_size = 0.055', 'tag_size = 0.055\nhand_labels = "static.c3d"')
    with pytest.raises(SessionFileError, match="hand_labels"):
        load_session(_write(tmp_path / "s", text))
    both = SPHERES.replace('colours = "white"', 'colours = "white"\ndictionary = "DICT_4X4_50"\n'
                           '\n[markers.ids]\nRASI = 0\n\n[markers.colours]\nRASI = "red"\n')
    both = both.replace('colours = "white"\n', '', 1)
    with pytest.raises(SessionFileError, match=r"markers\.colours\.RASI.*both a tag"):
        load_session(_write(tmp_path / "t", both))


def test_tag_ids_are_checked_against_their_dictionary(tmp_path):
    """DICT_4X4_50 holds ids 0..49 (OpenCV's dictionary has 50 codes); DICT_4X4_100 holds 77."""
    import cv2

    assert len(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50).bytesList) == 50
    text = VALID.replace("LASI = 1", "LASI = 49")
    assert load_session(_write(tmp_path / "s", text)).marker_set["LASI"] == 49
    text = VALID.replace("LASI = 1", "LASI = 77").replace('"DICT_4X4_50"', '"DICT_4X4_100"')
    assert load_session(_write(tmp_path / "t", text)).marker_set["LASI"] == 77


def test_excluded_cameras_take_no_part(tmp_path):
    text = VALID.replace('static_trial = "static"', 'static_trial = "static"\nexclude_cameras = ["cam_1"]')
    folder = _write(tmp_path / "s", text)
    (folder / "trials/walk/cam_1.mp4").unlink()   # an excluded camera's files need not exist
    s = load_session(folder)
    assert s.cameras == ("cam_0", "cam_2") and s.excluded == ("cam_1",)
    assert list(s.calibration) == list(s.floor) == ["cam_0", "cam_2"]
    assert list(s.trial_sources("walk")) == ["cam_0", "cam_2"]
    with pytest.raises(SessionFileError, match=r"--exclude-camera: leaving out cam_1, cam_2 leaves 1 camera"):
        s.exclude(["cam_2"])
    full = load_session(_write(tmp_path / "t"))
    fewer = full.exclude(["cam_0", "cam_0"])
    assert fewer.cameras == ("cam_1", "cam_2") and fewer.excluded == ("cam_0",)
    assert fewer.exclude(["cam_0"]) == fewer
    with pytest.raises(SessionFileError, match=r"--exclude-camera: 'cam_9' is not a camera .*cam_0, cam_1, cam_2"):
        full.exclude(["cam_9"])
    assert full.frames == {"static": 5}
