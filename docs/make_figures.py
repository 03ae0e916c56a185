"""Make the README's figures from a processed demo session.

    markerlab demo /tmp/demo
    python docs/make_figures.py /tmp/demo/session

writes ``docs/images/detections.png`` (one frame of the walking trial with the detected tags
and the markers reprojected from their triangulated positions) and
``docs/images/joint_angles.png`` (the walking trial's joint angles against the renderer's truth,
as ``markerlab run`` plots them).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import cv2
import numpy as np

from calibration.rig import CameraRig
from capture.app.session import load_session
from capture.detection import detect_aruco
from capture.sources import open_source
from capture.trajectories import MarkerTrajectories

IMAGES = Path(__file__).resolve().parent / "images"


def detections_figure(session, trial: str, camera: str, frame: int, out: Path) -> Path:
    """A frame with detected tag outlines (green, id written) and reprojected markers (red)."""
    image = open_source(session.trials[trial][camera]).read(frame)
    det = detect_aruco(image, session.dictionary)
    for tag_id, quad in zip(det.ids, det.corners):
        cv2.polylines(image, [np.round(quad * 16).astype(np.int32)], True, (60, 220, 60), 2,
                      cv2.LINE_AA, shift=4)
        x, y = quad.min(axis=0)
        cv2.putText(image, str(tag_id), (int(x), int(y) - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (60, 220, 60), 1, cv2.LINE_AA)
    rig = CameraRig.load(session.output / "calibration.toml")
    traj = MarkerTrajectories.from_c3d(session.output / trial / "markers.c3d")
    centres = [k for k, label in enumerate(traj.labels) if "_c" not in label]
    uv = rig[camera].project(traj.positions[frame, centres])
    for u, v in uv[np.all(np.isfinite(uv), axis=1)]:
        cv2.circle(image, (int(round(u * 16)), int(round(v * 16))), 4 * 16, (40, 40, 230), 2,
                   cv2.LINE_AA, shift=4)
    # crop to the subject
    seen = det.corners.reshape(-1, 2)
    if len(seen):
        (x0, y0), (x1, y1) = seen.min(axis=0) - 60, seen.max(axis=0) + 60
        h, w = image.shape[:2]
        image = image[max(0, int(y0)):min(h, int(y1)), max(0, int(x0)):min(w, int(x1))]
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), image)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("session", type=Path, help="a session processed by markerlab run/demo")
    parser.add_argument("--trial", default="walking")
    parser.add_argument("--camera", default=None, help="camera of the detections figure (first)")
    parser.add_argument("--frame", type=int, default=None, help="frame (middle of the trial)")
    args = parser.parse_args(argv)
    session = load_session(args.session)
    camera = args.camera or session.cameras[0]
    frame = session.document["trials"][args.trial]["frames"] // 2 if args.frame is None else args.frame
    print(detections_figure(session, args.trial, camera, frame, IMAGES / "detections.png"))
    shutil.copyfile(session.output / args.trial / "angles.png", IMAGES / "joint_angles.png")
    print(IMAGES / "joint_angles.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
