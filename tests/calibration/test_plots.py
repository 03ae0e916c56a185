"""Tests of calibration.plots: the camera layout figure."""

import cv2
import numpy as np
import pytest

from calibration.plots import PlotError, plot_camera_layout
from calibration.rig import CameraRig
from calibration.simulation import ring_of_cameras


def test_camera_layout_png(tmp_path):
    rng = np.random.default_rng(1)
    rig = CameraRig(ring_of_cameras(rng))
    plain = cv2.imread(str(plot_camera_layout(rig, tmp_path / "plain.png")))
    points = rng.normal([0, 0, 0.8], 0.3, (400, 30, 3))
    points[::7] = np.nan                                     # frames where markers are missing
    out = plot_camera_layout(rig, tmp_path / "new" / "layout.png", points=points,
                             volume=[[-1, -1, 0], [1, 1, 2]], title="cameras and volume")
    full = cv2.imread(str(out))
    assert out.parent.name == "new"
    assert plain.shape == full.shape == (414, 900, 3)        # 10 x 4.6 inches at 90 dpi
    assert (plain < 128).any()                               # the cameras are drawn
    # the volume's box, the marker cloud and the title change a few per cent of the pixels
    changed = np.abs(plain.astype(int) - full).sum(axis=-1) > 0
    assert changed.mean() > 0.01
    # a top-view volume (2 x 2 corners) is drawn in the top view only: the right half (the
    # side view) is the plain figure's
    flat = cv2.imread(str(plot_camera_layout(rig, tmp_path / "flat.png", volume=[[-1, -1], [1, 1]])))
    differs = np.abs(plain.astype(int) - flat).sum(axis=-1) > 0
    assert differs[:, :450].any() and not differs[:, 460:].any()


def test_camera_layout_bad_input_says_what_was_expected(tmp_path):
    rig = CameraRig(ring_of_cameras(np.random.default_rng(1)))
    with pytest.raises(PlotError, match=r"`volume` of shape \(2, 3\) or \(2, 2\).*got \(3,\)"):
        plot_camera_layout(rig, tmp_path / "a.png", volume=[1.0, 2.0, 3.0])
    with pytest.raises(PlotError, match=r"`points` of shape \(\.\.\., 3\).*got \(4, 2\)"):
        plot_camera_layout(rig, tmp_path / "b.png", points=np.zeros((4, 2)))
    assert not list(tmp_path.iterdir())                      # nothing written
