"""Corner accuracy and speed: saddle-point refinement against OpenCV, on exact renders.

Run:  python -m benchmarks.corners  (from the project root)

Boards are rendered exactly (synthetic_images/exact.py: jittered 8 x 8 supersampling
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

from calibration.boards import CharucoBoard, Chessboard
from synthetic_images.exact import board_corners as true_corners
from synthetic_images.exact import board_view as view
from synthetic_images.exact import render_board as render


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


# ---------------------------------------------------------------------------- tutorial photos
TUTORIAL_BOARD = CharucoBoard((5, 7), 0.04, 0.02, "DICT_6X6_250")


def _plain_saddle():
    """Context: board detection with the plain saddle fit (flat ink and paper assumed)."""
    import contextlib
    import functools

    import calibration.boards as boards
    from calibration.corners import refine_saddle

    @contextlib.contextmanager
    def ctx():
        boards.refine_saddle = functools.partial(refine_saddle, even_levels=False)
        try:
            yield
        finally:
            boards.refine_saddle = refine_saddle
    return ctx()


def _tutorial_views(files):
    from calibration.intrinsics import detect_views
    views = {r: detect_views(files, TUTORIAL_BOARD, refine=r)[0] for r in ("opencv", "saddle")}
    with _plain_saddle():
        views["plain"] = detect_views(files, TUTORIAL_BOARD, refine="saddle")[0]
    return views


def _colour_split(obj, img, K, D, rvecs, tvecs):
    """Mean calibration residual at corners of one colouring minus the other's, in the
    board frame (milli-squares), with its standard error."""
    res, colour = [], []
    for o, i, r, t in zip(obj, img, rvecs, tvecs):
        p = cv2.projectPoints(o, r, t, K, D)[0].reshape(-1, 2)
        H, _ = cv2.findHomography(o[:, :2], i)
        X = np.c_[o[:, :2], np.ones(len(o))] @ H.T
        q = X[:, :2] / X[:, 2:]
        jac = (H[None, :2, :2] - q[:, :, None] * H[None, 2, :2][:, None, :]) / X[:, 2, None, None]
        jac = jac * TUTORIAL_BOARD.square_length
        res.append(np.linalg.solve(jac, (i - p)[..., None])[..., 0])
        colour.append(np.round(o[:, :2] / TUTORIAL_BOARD.square_length).astype(int).sum(1) % 2)
    res, colour = np.concatenate(res) * 1000, np.concatenate(colour)
    a, b = res[colour == 1], res[colour == 0]
    return a.mean(0) - b.mean(0), np.sqrt(a.var(0) / len(a) + b.var(0) / len(b))


def _local_prediction(obj, img):
    """RMS error (px) of each corner predicted by the homography of its neighbours within
    2 squares (itself left out): corner noise, free of the lens model."""
    err = []
    for o, i in zip(obj, img):
        g = np.round(o[:, :2] / TUTORIAL_BOARD.square_length).astype(int)
        for k in range(len(o)):
            nb = np.flatnonzero((np.abs(g - g[k]).max(1) <= 2) & (np.arange(len(o)) != k))
            H, _ = cv2.findHomography(o[nb, :2], i[nb], 0)
            q = cv2.perspectiveTransform(o[k:k + 1, None, :2].astype(np.float64), H).reshape(2)
            err.append(i[k] - q)
    return float(np.sqrt(np.mean(np.sum(np.square(err), axis=1))))


def tutorial_photos(n_monte_carlo=300):
    """OpenCV's ChArUco calibration photos (img_00..03, 640 x 480): which focal length?"""
    root = Path(__file__).resolve().parents[2] / "shared" / "data" / "opencv_aruco_charuco_tutorial"
    if not root.is_dir():
        print(f"\n(no {root})")
        return
    files = [root / f"img_0{i}.jpg" for i in range(4)]
    size = (640, 480)
    views = _tutorial_views(files + [root / "chocclusion_original.jpg"])
    held_out = {r: v[4] for r, v in views.items()}
    views = {r: v[:4] for r, v in views.items()}
    obj = [v.detection.object_points.astype(np.float32) for v in views["opencv"]]
    img = {r: [v.detection.image_points.astype(np.float32) for v in vs] for r, vs in views.items()}
    assert all(np.array_equal(a.detection.ids, b.detection.ids)
               for r in views for a, b in zip(views[r], views["opencv"]))

    print("\nOpenCV ChArUco tutorial photos img_00..03 (5 x 7, 24 corners each; "
          "tutorial_camera_charuco.yml: fx 452.51 fy 456.77 cx 317.70 cy 277.75, RMS 0.182)")
    print("corners, saddle minus OpenCV (CharucoDetector's cornerSubPix), per photo: "
          "RMS / mean (px)")
    for k in range(4):
        for r in ("plain", "saddle"):
            d = img[r][k] - img["opencv"][k]
            print(f"  img_0{k} {r:6s}: RMS {np.sqrt(np.mean(np.sum(d * d, 1))):.3f}, "
                  f"mean ({d[:, 0].mean():+.3f}, {d[:, 1].mean():+.3f})")

    print("brightness slope inside each black square (grey levels per square, board frame; "
          "mean +- s.e. over 18 squares)")
    from calibration.corners import to_gray
    for k, f in enumerate(files):
        g = to_gray(cv2.imread(str(f))).astype(float)
        d = views["opencv"][k].detection
        H, _ = cv2.findHomography(d.object_points[:, :2], d.image_points)
        yy, xx = np.mgrid[0:size[1], 0:size[0]]
        q = np.c_[xx.ravel(), yy.ravel(), np.ones(xx.size)] @ np.linalg.inv(H).T
        bx = (q[:, 0] / q[:, 2] / 0.04).reshape(xx.shape)
        by = (q[:, 1] / q[:, 2] / 0.04).reshape(xx.shape)
        sl = []
        for a in range(5):
            for b in range(a % 2, 7, 2):      # black squares: a + b even
                fx, fy = bx - a - 0.5, by - b - 0.5
                m = (np.abs(fx) < 0.35) & (np.abs(fy) < 0.35)
                sl.append(np.linalg.lstsq(np.c_[fx[m], fy[m], np.ones(m.sum())], g[m],
                                          rcond=None)[0])
        sl = np.array(sl)
        se = sl.std(0) / np.sqrt(len(sl))
        print(f"  img_0{k}: along x {sl[:, 0].mean():+.2f} +- {se[0]:.2f}, along y "
              f"{sl[:, 1].mean():+.2f} +- {se[1]:.2f} (ink level {sl[:, 2].mean():.0f})")

    print("calibration (flags 0, 4 views): RMS, fx +- OpenCV's std, fy, cx, cy; residual "
          "split between the two corner colourings (milli-squares +- s.e.); local homography "
          "prediction RMS")
    fits = {}
    for r in ("opencv", "plain", "saddle"):
        _, K, D, rv, tv, std, _, _ = cv2.calibrateCameraExtended(obj, img[r], size, None, None)
        rms = float(np.sqrt(np.mean(np.concatenate([np.sum((cv2.projectPoints(
            o, a, b, K, D)[0].reshape(-1, 2) - i) ** 2, 1) for o, i, a, b in zip(
            obj, img[r], rv, tv)]))))
        fits[r] = K, D
        split, se = _colour_split(obj, img[r], K, D, rv, tv)
        print(f"  {r:6s}: RMS {rms:.4f}, fx {K[0, 0]:.1f} +- {std[0, 0]:.1f}, fy {K[1, 1]:.1f}, "
              f"cx {K[0, 2]:.1f}, cy {K[1, 2]:.1f} +- {std[3, 0]:.1f}; split ({split[0]:+.2f}, "
              f"{split[1]:+.2f}) +- ({se[0]:.2f}, {se[1]:.2f}); local {_local_prediction(obj, img[r]):.3f}")
    print("the same corners, other lens models: fx (fy, cy)")
    models = {"k3 = 0": cv2.CALIB_FIX_K3, "no distortion": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2
              | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
              "principal point at centre": cv2.CALIB_FIX_PRINCIPAL_POINT,
              "centre, k3 = 0": cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_FIX_K3}
    for name, flags in models.items():
        line = []
        for r in ("opencv", "saddle"):
            K = cv2.calibrateCamera(obj, img[r], size, None, None, flags=flags)[1]
            line.append(f"{r} {K[0, 0]:.1f} ({K[1, 1]:.1f}, {K[1, 2]:.1f})")
        print(f"  {name:26s}: " + ", ".join(line))

    print(f"sensitivity: fx from the OpenCV fit's projections plus noise ({n_monte_carlo} draws; "
          "median, 16-84 % and 5-95 % ranges)")
    rng = np.random.default_rng(0)
    _, K, D, rv, tv = cv2.calibrateCamera(obj, img["opencv"], size, None, None)
    proj = [cv2.projectPoints(o, a, b, K, D)[0].reshape(-1, 2) for o, a, b in zip(obj, rv, tv)]
    for sigma in (0.1, 0.16, 0.2):
        fx = np.array([cv2.calibrateCamera(obj, [(p + rng.normal(0, sigma, p.shape)).astype(
            np.float32) for p in proj], size, None, None)[1][0, 0] for _ in range(n_monte_carlo)])
        q = np.percentile(fx, [5, 16, 50, 84, 95])
        print(f"  noise {sigma:.2f} px: median {q[2]:.1f}, 16-84 % {q[1]:.1f}-{q[3]:.1f}, "
              f"5-95 % {q[0]:.1f}-{q[4]:.1f}")
    # the renders below have no distortion: exact projections of such a camera plus noise
    proj0 = [cv2.projectPoints(o, a, b, K, None)[0].reshape(-1, 2) for o, a, b in zip(obj, rv, tv)]
    rng0 = np.random.default_rng(1)
    fx = np.array([cv2.calibrateCamera(obj, [(p + rng0.normal(0, 0.01, p.shape)).astype(
        np.float32) for p in proj0], size, None, None)[1][0, 0] for _ in range(n_monte_carlo)])
    print(f"  same K and poses without distortion (the renders' case), noise 0.01 px: fx error "
          f"{np.mean(fx) - K[0, 0]:+.1f} +- {np.std(fx):.1f} (std)")
    fx0 = fits["opencv"][0][0, 0]
    shift = fits["saddle"][0][0, 0] - fx0
    diff = [s - o for s, o in zip(img["saddle"], img["opencv"])]
    fx = np.array([cv2.calibrateCamera(obj, [(o + d * rng.choice([-1, 1], (len(d), 1))).astype(
        np.float32) for o, d in zip(img["opencv"], diff)], size, None, None)[1][0, 0]
        for _ in range(n_monte_carlo)])
    print(f"  OpenCV corners plus the saddle-OpenCV differences with random signs per corner: "
          f"|fx change| >= the actual {abs(shift):.1f} px in {100 * np.mean(np.abs(fx - fx0) >= abs(shift)):.0f} % "
          "of draws")

    print("held out: img_0k left out of the calibration (3 views), or the 5th photo "
          "chocclusion_original.jpg (16 corners, not used by any fit); PnP RMS (px) of "
          "that photo's corners of each refiner")
    for test in range(5):
        train = [k for k in range(4) if k != test]
        line = []
        for r in ("opencv", "saddle"):
            _, K, D, _, _ = cv2.calibrateCamera([obj[k] for k in train], [img[r][k] for k in train],
                                                size, None, None)
            errs = []
            for rt in ("opencv", "saddle"):
                d = held_out[rt].detection if test == 4 else views[rt][test].detection
                _, rvec, tvec = cv2.solvePnP(d.object_points, d.image_points, K, D)
                p = cv2.projectPoints(d.object_points, rvec, tvec, K, D)[0].reshape(-1, 2)
                errs.append(np.sqrt(np.mean(np.sum((p - d.image_points) ** 2, 1))))
            line.append(f"{r} fit (fx {K[0, 0]:5.1f}): {errs[0]:.3f} / {errs[1]:.3f}")
        name = f"img_0{test}" if test < 4 else "chocclusion"
        print(f"  {name:11s} " + "; ".join(line))

    print("renders of the four photos' views, exact (no distortion: K and poses of a fit to "
          "the photos), blur 1.0 px, noise 1.5 grey, JPEG 94, ink 45 / paper 218 with the "
          "photos' lighting planes x scale; corner RMS vs truth (px), colouring split "
          "(milli-squares) and fx of a calibration (flags 0) of the 4 renders")
    _, K_cv, _, rv_cv, tv_cv = cv2.calibrateCamera(obj, img["opencv"], size, None, None)
    for scale in (0.0, 1.0, 3.0):
        frames, Hs = _tutorial_renders(K_cv, rv_cv, tv_cv, 1.0, 1.5, scale, 3)
        line = []
        for r in ("opencv", "plain", "saddle"):
            px, split, fx, _ = _render_scores(frames, Hs, r)
            line.append(f"{r} {px:.3f} px, split ({split[0]:+.2f}, {split[1]:+.2f}), fx {fx:.1f}")
        print(f"  lighting x{scale:g} (true fx {K_cv[0, 0]:.1f}): " + "; ".join(line))
    print("fx from renders of the photos' views (even lighting, blur 1.0 px), 8 draws of the "
          "pixel grid's phase (principal point moved by up to +-0.5 px; the renderer's "
          "supersampling jitter is fixed per pixel): fx error mean +- s.e. (min..max), px; "
          "corner RMS and the RMS of its part common to all draws")
    for name, r in (("OpenCV fit's K and poses", "opencv"), ("saddle fit's K and poses", "saddle")):
        _, K0, _, rv0, tv0 = cv2.calibrateCamera(obj, img[r], size, None, None)
        for noise in (0.0, 1.5):
            rng = np.random.default_rng(5)
            err = {x: [] for x in ("opencv", "saddle")}
            corner = {x: [] for x in err}
            for seed in range(8):
                K1 = K0.copy()
                K1[:2, 2] += rng.uniform(-0.5, 0.5, 2)
                frames, Hs = _tutorial_renders(K1, rv0, tv0, 1.0, noise, 0.0, seed,
                                               jpeg=noise > 0)
                for x in err:
                    _, _, fx, e = _render_scores(frames, Hs, x)
                    err[x].append(fx - K1[0, 0])
                    corner[x].append(e)
            line = []
            for x, e in err.items():
                c = np.array(corner[x])                       # (draws, corners, 2)
                common = np.sqrt(np.mean(np.sum(c.mean(0) ** 2, axis=1)))
                line.append(f"{x} {np.mean(e):+.1f} +- {np.std(e) / np.sqrt(len(e)):.1f} "
                            f"({min(e):+.1f}..{max(e):+.1f}), corners "
                            f"{np.sqrt(np.mean(np.sum(c ** 2, axis=2))):.4f} / {common:.4f} px")
            what = "noise 1.5, JPEG 94" if noise else "no noise"
            print(f"  {name} (fx {K0[0, 0]:.1f}), {what}: " + "; ".join(line))


def _tutorial_renders(K, rvecs, tvecs, blur, noise, lighting, seed, jpeg=True):
    from synthetic_images.exact import board_homography as homography
    size = (640, 480)
    Hs = [homography(K, cv2.Rodrigues(a)[0], b.ravel()) for a, b in zip(rvecs, tvecs)]
    yy, xx = np.mgrid[0:size[1], 0:size[0]] - np.array([[[240.0]], [[320.0]]])
    ink = 45 + lighting * (-0.06 * xx + 0.01 * yy)         # the photos' planes (grey per px)
    paper = 218 + lighting * (-0.035 * xx - 0.03 * yy)
    rng = np.random.default_rng(seed)
    frames = []
    for H in Hs:
        f = (render(TUTORIAL_BOARD, H, size).astype(float) - 20) / 210
        im = cv2.GaussianBlur(ink + (paper - ink) * f, (0, 0), blur) + rng.normal(0, noise, f.shape)
        im = np.clip(np.round(im), 0, 255).astype(np.uint8)
        if jpeg:
            im = cv2.imdecode(cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 94])[1], 0)
        frames.append(im)
    return frames, Hs


def _render_scores(frames, Hs, refine):
    """Corner RMS vs truth (px), colouring split (milli-squares), fx of a calibration and
    the corner errors (N, 2) in id order (px; the board is found whole in these renders)."""
    errs, oo, ii, px, colour = [], [], [], [], []
    for H, im in zip(Hs, frames):
        if refine == "plain":
            with _plain_saddle():
                d = TUTORIAL_BOARD.detect(im)
        else:
            d = TUTORIAL_BOARD.detect(im, refine=refine)
        q = np.c_[d.image_points, np.ones(len(d))] @ np.linalg.inv(H).T
        errs.append((q[:, :2] / q[:, 2:] - d.object_points[:, :2]) / 0.04 * 1000)
        oo.append(d.object_points.astype(np.float32))
        ii.append(d.image_points.astype(np.float32))
        px.append(d.image_points - true_corners(TUTORIAL_BOARD, H)[d.ids])
        colour.append(np.round(d.object_points[:, :2] / 0.04).astype(int).sum(1) % 2)
    e, colour, px = np.concatenate(errs), np.concatenate(colour), np.concatenate(px)
    split = e[colour == 1].mean(0) - e[colour == 0].mean(0)
    fx = cv2.calibrateCamera(oo, ii, (640, 480), None, None)[1][0, 0]
    return float(np.sqrt(np.mean(np.sum(px ** 2, axis=1)))), split, fx, px


def main():
    # the rig's case: 54/40.5 mm squares/markers, 27 px squares at 2.5 m from 960 x 540 cameras
    rig = CharucoBoard((5, 7), 0.054, 0.0405, "DICT_4X4_50")
    accuracy(rig, [27], [0, 30, 45, 60], noise=0.0)
    accuracy(rig, [20, 27, 40, 80], [30, 45, 60], noise=2.0)
    accuracy(Chessboard((7, 4), 0.04), [20, 40, 80], [30, 60], noise=2.0)
    speed(rig)
    real_data()
    tutorial_photos()


if __name__ == "__main__":
    if sys.argv[1:] == ["tutorial"]:
        tutorial_photos()
    else:
        main()
