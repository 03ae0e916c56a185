"""``markerlab board check``: what it accepts as a photo or video of the board."""

import cv2
import numpy as np
import pytest

from capture.app.cli import main


def _check(path, capsys):
    code = main(["board", "check", str(path), "--squares", "5", "4", "--square-mm", "40"])
    return code, capsys.readouterr()


@pytest.mark.parametrize("name, content, words", [
    ("README.txt", b"a text file, not a photo\n" * 40, "Expected a photo (.png"),
    ("photo.png", b"", "Could not read"),
    ("photo.jpg", bytes(range(256)) * 20, "Could not read"),
])
def test_not_a_photo_or_video(tmp_path, capsys, name, content, words):
    path = tmp_path / name
    path.write_bytes(content)
    code, out = _check(path, capsys)
    assert code == 2, out
    assert words in out.err and name in out.err, out.err
    assert "[mjpeg" not in out.err and "[mov" not in out.err and "Traceback" not in out.err


def test_folder_and_incomplete_video(tmp_path, capfd):
    code = main(["board", "check", str(tmp_path), "--squares", "5", "4"])
    assert code == 2 and "is a folder" in capfd.readouterr().err
    path = tmp_path / "board.mp4"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (160, 120))
    for i in range(10):
        w.write(np.full((120, 160, 3), 20 * i, np.uint8))
    w.release()
    path.write_bytes(path.read_bytes()[:2000])
    code = main(["board", "check", str(path), "--squares", "5", "4"])
    err = capfd.readouterr().err
    assert code == 2 and "the file is incomplete" in err and "moov atom" not in err, err
