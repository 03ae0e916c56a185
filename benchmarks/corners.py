"""Corner accuracy and speed: saddle-point refinement against OpenCV, on exact renders.

Run:  /work/venv/bin/python benchmarks/corners.py  (from the project root)

Boards are rendered exactly (tests/calibration/render_board.py: jittered 8 x 8 supersampling
of OpenCV's own pattern through a homography), so the true corners are known. For each size
(pixels per square) and tilt, the RMS distance to the truth is printed for
- OpenCV: CharucoDetector.detectBoard (its internal cornerSubPix), or for chessboards
  findChessboardCorners + cornerSubPix (5, 5) as in OpenCV's calibration test;
- OpenCV + tryRefineMarkers (ChArUco);
- saddle: markerlab's saddle-point fit (calibration.corners.refine_saddle via board.detect).
Speed: time of the saddle refinement against cornerSubPix on the same corners, same process.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from calibration.boards import CharucoBoard, Chessboard  # noqa: E402
from tests.calibration.render_board import render, true_corners, view  # noqa: E402


def rms(det, truth):
    if len(det) == 0:
        return float("nan")
    e = det.image_points - truth[det.ids]
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


def opencv_refined_markers(board, image):
    cp = cv2.aruco.CharucoParameters()
    cp.tryRefineMarkers = True
    det = cv2.aruco.CharucoDetector(board.cv_board, cp, cv2.aruco.DetectorParameters())
    gray = 255 - image if board.inverted else image
    corners, ids, _, _ = det.detectBoard(gray)
    if ids is None:
        return None
    from calibration.boards import BoardDetection
    ids = ids.ravel()
    return BoardDetection(ids, board.object_points[ids], corners.reshape(-1, 2))


def accuracy(board, sizes, tilts, noise, n_views=3, seed=0):
    rng = np.random.default_rng(seed)
    print(f"\n{board.describe()}, noise sigma {noise} grey levels, blur 0.5 px, {n_views} views each")
    print(f"{'px/sq':>6} {'tilt':>5} {'n':>4} {'OpenCV':>8} {'+refMk':>8} {'saddle':>8}")
    rows = []
    for px in sizes:
        for tilt in tilts:
            r = {"opencv": [], "refine": [], "saddle": []}
            n = 0
            for _ in range(n_views):
                H, *_ = view(board, px_per_square=px, tilt_deg=tilt,
                             tilt_axis_deg=float(rng.uniform(0, 180)),
                             roll_deg=float(rng.uniform(-30, 30)), size=(960, 540))
                img = render(board, H, (960, 540), blur_sigma=0.5, noise_sigma=noise, rng=rng)
                truth = true_corners(board, H)
                ours = board.detect(img)
                if len(ours) == 0:
                    continue
                n += len(ours)
                base = board.detect(img, refine="opencv" if isinstance(board, Chessboard) else "none")
                r["opencv"].append(rms(base, truth) ** 2 * len(base))
                r["saddle"].append(rms(ours, truth) ** 2 * len(ours))
                if isinstance(board, CharucoBoard):
                    d = opencv_refined_markers(board, img)
                    if d is not None:
                        r["refine"].append((rms(d, truth) ** 2 * len(d), len(d)))
            if n == 0:
                print(f"{px:6d} {tilt:5d}    0  (board not detected)")
                continue
            o = np.sqrt(sum(r["opencv"]) / n)
            s = np.sqrt(sum(r["saddle"]) / n)
            f = (np.sqrt(sum(a for a, _ in r["refine"]) / max(1, sum(b for _, b in r["refine"])))
                 if r["refine"] else float("nan"))
            print(f"{px:6d} {tilt:5d} {n:4d} {o:8.3f} {f:8.3f} {s:8.3f}")
            rows.append((px, tilt, o, f, s))
    worst = max(row[4] for row in rows)
    print(f"worst saddle RMS {worst:.3f} px; worst OpenCV RMS {max(row[2] for row in rows):.3f} px")
    return rows


def speed(board, repeats=20):
    from calibration.boards import _local_axes
    from calibration.corners import refine_saddle

    H, *_ = view(board, px_per_square=27, tilt_deg=40, tilt_axis_deg=20, size=(960, 540))
    img = render(board, H, (960, 540), blur_sigma=0.5, noise_sigma=1.0)
    det = board.detect(img, refine="none")
    half, _ = board._window_half_width
    axes = _local_axes(det.object_points[:, :2], det.image_points, det.object_points[:, :2], half)
    # start both from the same perturbed estimates, so both have work to do
    corners = det.image_points + np.random.default_rng(0).uniform(-0.5, 0.5, det.image_points.shape)
    t0 = time.perf_counter()
    for _ in range(repeats):
        refine_saddle(img, corners, axes)
    t_saddle = (time.perf_counter() - t0) / repeats
    t0 = time.perf_counter()
    for _ in range(repeats):
        cv2.cornerSubPix(img, corners.astype(np.float32).reshape(-1, 1, 2).copy(), (5, 5), (-1, -1),
                         (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1))
    t_cv = (time.perf_counter() - t0) / repeats
    t0 = time.perf_counter()
    for _ in range(repeats):
        board.detect(img, refine="none")
    t_detect = (time.perf_counter() - t0) / repeats
    print(f"\nspeed, {len(corners)} corners, 960 x 540: saddle {1e3 * t_saddle:.2f} ms, "
          f"cornerSubPix {1e3 * t_cv:.2f} ms (ratio {t_saddle / t_cv:.1f}), "
          f"whole OpenCV detection {1e3 * t_detect:.2f} ms (saddle adds {100 * t_saddle / t_detect:.0f}%)")


def real_data():
    """Real images (../shared/data): calibration RMS and planarity, OpenCV vs saddle corners."""
    import glob
    import tomllib

    from calibration.intrinsics import calibrate_camera

    root = Path(__file__).resolve().parents[2] / "shared" / "data"
    files = sorted(glob.glob(str(root / "opencv_stereo_chessboard" / "left*.jpg")))
    if files:
        print("\nOpenCV stereo chessboards (left, 13 views, flags 0, no rejection): calibration RMS")
        for refine in ("opencv", "saddle"):
            cam, rep = calibrate_camera(files, Chessboard((9, 6), 1.0), refine=refine, max_views=None,
                                        reject_outliers=False, warn=False)
            K = cam.matrix
            print(f"  {refine:7s} RMS {rep.rms_px:.4f} px, fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} "
                  f"cx {K[0, 2]:.2f} cy {K[1, 2]:.2f}")
    post = root / "caliscope_multicam" / "post_optimization"
    if post.is_dir():
        print("\ncaliscope inverted ChArUco videos: RMS residual of a homography fitted to the corners "
              "after undistortion with caliscope's calibration (median over every 3rd frame)")
        board = CharucoBoard((4, 5), 0.054, 0.0405, "DICT_4X4_1000", inverted=True)
        cams = tomllib.loads((post / "camera_array.toml").read_text())["cameras"]
        for cam in range(4):
            K = np.array(cams[str(cam)]["matrix"])
            dist = np.array(cams[str(cam)]["distortions"])
            cap = cv2.VideoCapture(str(post / "calibration" / "extrinsic" / f"cam_{cam}.mp4"))
            res = {"none": [], "saddle": []}
            k = 0
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                if k % 3 == 0:
                    for refine in res:
                        d = board.detect(frame, refine=refine)
                        if len(d) < 8:
                            continue
                        u = cv2.undistortPoints(d.image_points.reshape(-1, 1, 2), K, dist, P=K).reshape(-1, 2)
                        H, _ = cv2.findHomography(d.object_points[:, :2], u)
                        p = cv2.perspectiveTransform(d.object_points[:, :2].reshape(-1, 1, 2), H).reshape(-1, 2)
                        res[refine].append(np.sqrt(np.mean(np.sum((p - u) ** 2, axis=1))))
                k += 1
            print(f"  cam {cam}: OpenCV {np.median(res['none']):.3f} px, saddle {np.median(res['saddle']):.3f} px "
                  f"({len(res['saddle'])} frames)")


def main():
    # the rig's case: 54/40.5 mm squares/markers, 27 px squares at 2.5 m from 960 x 540 cameras
    rig = CharucoBoard((5, 7), 0.054, 0.0405, "DICT_4X4_50")
    accuracy(rig, [27], [0, 30, 45, 60], noise=0.0)
    accuracy(rig, [20, 27, 40, 80], [30, 45, 60], noise=2.0)
    accuracy(Chessboard((7, 4), 0.04), [20, 40, 80], [30, 60], noise=2.0)
    speed(rig)
    real_data()


if __name__ == "__main__":
    main()
