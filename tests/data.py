"""The tests' data: where the real reference data lives (../shared/data), and the small rendered
sessions of the end-to-end tests (rendered once per test run by the fixtures of conftest.py)."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"

#: The rendered session of the command-line tests (make_session arguments; ``markers`` is
#: "aruco" or "colour"): four cameras at 1280 x 720, 30 walking frames. Smaller images or fewer
#: cameras cannot calibrate the model on the static trial: with three cameras each side's lateral
#: tags face one camera only, and at 960 x 540 or 640 x 480 the 60 mm landmark tags are 12-17 px,
#: too small to decode reliably.
CLI_SESSION = {"cameras": 4, "size": (1280, 720), "frames": 30, "static_frames": 3, "calibration_frames": 40,
               "seed": 1}

#: The rendered sessions of identical spheres (make_session arguments; ``colours`` 1 or 3 is added):
#: the default 4 cameras at 1280 x 720 (at 960 x 540 the spheres' images, 3-4 px in radius, put the
#: walking markers above 1 mm RMS) and 20 walking frames (0.4 s, a step), as small as
#: still shows the labelling, marker and angle targets; one frame of calibration footage (the
#: tests process them with the true calibration: calibrating is tested on the tag sessions).
SPHERES_SESSION = {"cameras": 4, "size": (1280, 720), "frames": 20, "static_frames": 3, "calibration_frames": 1,
                   "seed": 1, "markers": "spheres"}

#: The rendered session of the rig-calibration tests: 4 cameras (at the corners of the volume,
#: 90 deg apart), 24 frames of the hand-held board, the floor board; PNG frames (exact bytes).
RIG_SESSION = {"cameras": 4, "size": (960, 540), "frames": 1, "static_frames": 1, "calibration_frames": 24,
               "seed": 0, "images": True}


def shared_data(name: str) -> Path:
    """Path of one folder of ../shared/data, or skip the test with the reason."""
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"reference data folder {path} is not present (it ships beside the project as ../shared/data)")
    return path
