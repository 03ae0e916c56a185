"""A small session folder for the tests of session.toml and the command line: every file exists
(placeholders), nothing can be processed."""

import textwrap

CAMERAS = ("cam_0", "cam_1", "cam_2")

VALID = textwrap.dedent("""\
    static_trial = "static"

    [session]
    format = 1
    name = "lab"
    frame_rate = 100.0

    [cameras]
    names = ["cam_0", "cam_1", "cam_2"]

    [cameras.calibration]
    cam_0 = "calibration/cam_0.mp4"
    cam_1 = "calibration/cam_1.mp4"
    cam_2 = "calibration/cam_2"

    [cameras.floor]
    cam_0 = "floor/cam_0.png"
    cam_1 = "floor/cam_1.png"
    cam_2 = "floor/cam_2.png"

    [calibration_board]
    type = "charuco"
    squares = [8, 6]
    square_length = 0.075
    marker_length = 0.056
    dictionary = "DICT_5X5_100"

    [floor_board]
    type = "charuco"
    squares = [10, 7]
    square_length = 0.12
    marker_length = 0.09
    dictionary = "DICT_5X5_100"
    inverted = false
    legacy = false

    [markers]
    kind = "aruco"
    dictionary = "DICT_4X4_50"
    tag_size = 0.055

    [markers.ids]
    RASI = 0
    LASI = 1

    [trials.static]
    static = true
    frames = 5
    landmarks = ["RASI", "LASI"]

    [trials.static.videos]
    cam_0 = "trials/static/cam_0.mp4"
    cam_1 = "trials/static/cam_1.mp4"
    cam_2 = "trials/static/cam_2.mp4"

    [trials.walk]
    static = false

    [trials.walk.videos]
    cam_0 = "trials/walk/cam_0.mp4"
    cam_1 = "trials/walk/cam_1.mp4"
    cam_2 = "trials/walk/cam_2.mp4"

    [model]
    file = "default"
    """)


def write_folder(folder, text=VALID, *, media=True):
    """A session folder with `text` as session.toml and a placeholder file at every media path
    (enough for load_session, which checks that they exist)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "session.toml").write_text(text)
    if media:
        for cam in CAMERAS:
            for rel in (f"calibration/{cam}.mp4", f"floor/{cam}.png", f"trials/static/{cam}.mp4",
                        f"trials/walk/{cam}.mp4"):
                (folder / rel).parent.mkdir(parents=True, exist_ok=True)
                (folder / rel).write_bytes(b"x")
        (folder / "calibration" / "cam_2").mkdir(exist_ok=True)
    return folder
