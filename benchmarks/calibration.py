"""Rig calibration: markerlab's bundle adjustment against OpenCV 5's cv2.calibrateMultiview.

Both run in this process on the same detections:

1. Synthetic: 4 cameras, 100 board views (10 x 7 corners, 50 mm), Gaussian pixel noise
   0.3 px, ground truth known. calibrateMultiview diverges on partial views, so it gets the
   full-board views only; markerlab gets the same full-board views (like for like) and then
   every view (partial ones too). Accuracy is each camera's centre and orientation relative
   to camera 0 (both methods fix camera 0), compared with the truth.
2. Real: caliscope's 4-webcam footage (57 frames, inverted ChArUco, 54 mm squares): both on
   the full-board views, markerlab also on all; the board's adjacent-corner spacing
   triangulated (linear) with each rig, against the printed 54.0 mm.

The synthetic rigs come from calibration.simulation. Run:

    python benchmarks/calibration.py [all | synthetic | wand | real | rendered [FOLDER] |
                                      desynchronised [SEEDS]]

``all`` (the default) runs synthetic, wand, real and rendered; ``desynchronised`` runs the
desynchronised synthetic rig over SEEDS seeds (8) and the caliscope consistency study.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
# run as a script, this folder comes first on sys.path and this file's name would shadow the
# calibration package: the repository's root goes first
sys.path.insert(0, str(ROOT))

from calibration.boards import CharucoBoard  # noqa: E402
from calibration.bundle import board_image_points, bundle_adjust, triangulate_linear  # noqa: E402
from calibration.camera import Camera  # noqa: E402
from calibration.rig import CameraRig  # noqa: E402
from calibration.rig_calibration import detect_board_views  # noqa: E402
from calibration.simulation import (  # noqa: E402
    board_views,
    grid_points,
    ring_of_cameras,
    unposed_guess,
)


def multiview(cams0, img, obj):
    """cv2.calibrateMultiview on views where the whole board is seen; cameras in cam 0's frame."""
    full = np.isfinite(img[..., 0]).all(axis=-1)
    n_cams, n_frames = full.shape
    objp = [obj.astype(np.float32)] * n_frames
    ip = [[np.nan_to_num(img[c, f]).astype(np.float32) for f in range(n_frames)]
          for c in range(n_cams)]
    t = time.perf_counter()
    rms, Ks, ds, Rs, Ts = cv2.calibrateMultiview(
        objp, ip, [c.size for c in cams0], full.astype(np.uint8), np.zeros(n_cams, np.uint8),
        None, None, None, None)
    seconds = time.perf_counter() - t
    cams = []
    for c, K, d, r, tv in zip(cams0, Ks, ds, Rs, Ts):
        K = np.array(K, float)
        K[0, 1] = 0.0
        cams.append(Camera(c.name, c.size, K, np.ravel(d)[:5], np.ravel(r), np.ravel(tv)))
    return cams, seconds, rms


def errors(cams, truth):
    """Centre (mm) and orientation (deg) errors of each camera relative to camera 0."""
    T0 = truth[0].T_cam_lab
    centre, angle = [], []
    for est, true in zip(cams, truth):
        T = np.asarray(est.T_cam_lab) @ T0                       # into the true lab frame
        R = T[:3, :3]
        centre.append(1e3 * np.linalg.norm(-R.T @ T[:3, 3] - true.center))
        angle.append(np.rad2deg(Rotation.from_matrix(R @ true.rotation_matrix.T).magnitude()))
    return np.array(centre[1:]), np.array(angle[1:])


def spacing_mm(rig, img):
    p = triangulate_linear(list(rig), img)
    g = p.reshape(len(p), 4, 3, 3)
    s = np.concatenate([np.linalg.norm(np.diff(g, axis=2), axis=-1).reshape(len(p), -1),
                        np.linalg.norm(np.diff(g, axis=1), axis=-1).reshape(len(p), -1)], axis=1)
    s = 1e3 * s[np.isfinite(s).any(axis=1)]
    per_frame = np.nanmean(s, axis=1)
    return (np.nanmean(s), np.nanstd(s), per_frame.max() - per_frame.min(),
            np.percentile(per_frame, 95) - np.percentile(per_frame, 5))


def synthetic():
    rng = np.random.default_rng(7)
    cams = ring_of_cameras(rng)
    obj = grid_points()
    img, _ = board_views(cams, obj, 100, rng, noise=0.3)
    full = np.isfinite(img[..., 0]).all(axis=-1)
    img_full = np.where(full[..., None, None], img, np.nan)
    print(f"synthetic: 4 cameras, 100 frames, {int(np.isfinite(img[..., 0, 0]).sum())} views "
          f"({int(full.sum())} full-board), noise 0.3 px")
    c0 = time.process_time()
    mv, t_mv, rms_mv = multiview(cams, img_full, obj)
    cpu_mv = time.process_time() - c0
    init = [unposed_guess(c) for c in cams]
    t, c0 = time.perf_counter(), time.process_time()
    ours_full = bundle_adjust(init, img_full, obj)
    t_full, cpu_full = time.perf_counter() - t, time.process_time() - c0
    t, c0 = time.perf_counter(), time.process_time()
    ours_all = bundle_adjust(init, img, obj)
    t_all, cpu_all = time.perf_counter() - t, time.process_time() - c0
    rows = [("cv2.calibrateMultiview (full views)", mv, t_mv),
            ("markerlab bundle_adjust (full views)", ours_full.cameras, t_full),
            ("markerlab bundle_adjust (all views)", ours_all.cameras, t_all)]
    print(f"{'method':40s} {'centre err mm (max/mean)':>26s} {'rot err deg (max/mean)':>24s} {'time s':>8s}")
    res = {}
    for name, c, sec in rows:
        ce, ro = errors(c, cams)
        res[name] = (ce, ro, sec)
        print(f"{name:40s} {ce.max():12.3f} / {ce.mean():6.3f} {ro.max():12.4f} / {ro.mean():6.4f} {sec:8.2f}")
    ce_mv, ro_mv, _ = res[rows[0][0]]
    ce_f, ro_f, _ = res[rows[1][0]]
    print(f"ratio (multiview / markerlab, full views): centre error {ce_mv.mean() / ce_f.mean():.2f}x, "
          f"rotation error {ro_mv.mean() / ro_f.mean():.2f}x, time {t_full / t_mv:.1f}x slower "
          f"(CPU {cpu_full / cpu_mv:.1f}x: {cpu_full:.2f} s against {cpu_mv:.2f} s)")
    print(f"bundle adjustment, 4 cameras x 100 frames (all views): {t_all:.2f} s wall, "
          f"{cpu_all:.2f} s CPU ({ours_all.n_iterations} residual evaluations)")


def wand():
    """Board views in the middle of the volume only, then the wand through all of it."""
    from calibration.bundle import WandObservations

    rng = np.random.default_rng(21)
    cams = ring_of_cameras(rng)
    obj = grid_points()
    img, _ = board_views(cams, obj, 40, rng, noise=0.3, spread=0.25)
    n = 300
    a = np.array([0, 0, 0.9]) + rng.uniform([-1.0, -1.0, -0.7], [1.0, 1.0, 0.9], (n, 3))
    d = rng.normal(size=(n, 3))
    b = a + 0.5 * d / np.linalg.norm(d, axis=-1, keepdims=True)
    px = np.stack([c.project(np.stack([a, b], axis=1)) for c in cams])
    px += rng.normal(0, 0.3, px.shape)
    px[~np.stack([c.in_image(p) for c, p in zip(cams, px)])] = np.nan
    w = WandObservations(px, 0.5)
    init = [unposed_guess(c) for c in cams]
    print(f"\nwand: 40 board frames in the central 0.5 m, then a 500 mm wand in {n} frames over "
          "2 x 2 x 1.6 m, 0.3 px noise")
    print(f"{'adjustment':30s} {'centre err mm (max/mean)':>26s} {'rot err deg (max/mean)':>24s} "
          f"{'wand mm (mean +/- std)':>24s} {'time s':>7s}")
    for name, kw in [("board only", {}), ("board + wand", {"wand": w})]:
        t = time.perf_counter()
        r = bundle_adjust(init, img, obj, **kw)
        sec = time.perf_counter() - t
        ce, ro = errors(r.cameras, cams)
        ends = triangulate_linear(list(r.cameras), px)
        L = 1e3 * np.linalg.norm(ends[:, 0] - ends[:, 1], axis=-1)
        print(f"{name:30s} {ce.max():12.3f} / {ce.mean():6.3f} {ro.max():12.4f} / {ro.mean():6.4f} "
              f"{np.nanmean(L):14.3f} +/- {np.nanstd(L):5.3f} {sec:7.2f}")


def caliscope_views():
    """Caliscope's post_optimization recording: (board, caliscope's own rig, board image points
    (cameras, frames, 12, 2) detected in its four videos), or None without the data."""
    root = ROOT.parent / "shared" / "data" / "caliscope_multicam" / "post_optimization"
    if not root.is_dir():
        return None
    board = CharucoBoard((4, 5), 0.054, 0.0405, "DICT_4X4_1000", inverted=True)
    initial = CameraRig.load(root / "camera_array.toml")
    img = np.stack([board_image_points(detect_board_views(
        n, root / "calibration" / "extrinsic" / f"{n}.mp4", board)[0], 12) for n in initial.names])
    return board, initial, img


def real():
    data = caliscope_views()
    if data is None:
        print("caliscope data not found; real-data comparison skipped")
        return
    board, initial, img = data
    full = np.isfinite(img[..., 0]).all(axis=-1)
    img_full = np.where(full[..., None, None], img, np.nan)
    print(f"\nreal (caliscope post_optimization): {int(np.isfinite(img[..., 0, 0]).sum())} views, "
          f"{int(full.sum())} full-board; adjacent-corner spacing, printed 54.000 mm")
    mv, t_mv, rms_mv = multiview(list(initial), img_full, board.object_points)
    t = time.perf_counter()
    ours_full = bundle_adjust(list(initial), img_full, board.object_points)
    t_full = time.perf_counter() - t
    t = time.perf_counter()
    ours_all = bundle_adjust(list(initial), img, board.object_points)
    t_all = time.perf_counter() - t

    def kept(result, im):
        out = im.copy()
        out[~np.isfinite(result.view_rms_px)] = np.nan
        return out

    rows = [("caliscope camera_array.toml (all views)", list(initial), img, float("nan")),
            ("cv2.calibrateMultiview (full views)", mv, img_full, t_mv),
            ("markerlab bundle_adjust (full views)", ours_full.cameras, kept(ours_full, img_full), t_full),
            ("markerlab bundle_adjust (all views)", ours_all.cameras, kept(ours_all, img), t_all)]
    print(f"{'rig':42s} {'mean mm':>8s} {'std mm':>7s} {'max-min':>8s} {'p5-p95':>7s} {'time s':>7s}")
    for name, c, im, sec in rows:
        m, s, rng_, p = spacing_mm(c, im)
        print(f"{name:42s} {m:8.3f} {s:7.3f} {rng_:8.3f} {p:7.3f} {sec:7.2f}")
    print(f"cv2.calibrateMultiview RMS {rms_mv:.3f} px; markerlab RMS per camera (all views) "
          + ", ".join(f"{r:.2f}" for r in ours_all.rms_px) + f" px, {len(ours_all.desynchronised)} "
          "desynchronised views left out")


def desynchronised(seeds=8):
    """Unsynchronised cameras, truth known: the RMS test alone against the chi-square test.

    The rig and board views of `synthetic()` (80 frames, 0.15 px noise); the board moves at
    0.5 m/s and 1 rad/s (random directions per frame), and every view catches it at its own
    instant, uniform within +/- 5, 20, 8, 8 ms of the frame's (cam_1 the worst, like
    caliscope's cam_1). Camera errors against the truth, for bundle_adjust with its RMS test
    only (the default) and with ``consistency_alpha=0.01``.
    """
    print(f"\ndesynchronised synthetic rig ({seeds} seeds): centre error mm (mean over cameras "
          "1-3), rotation deg, views left out")
    print(f"{'seed':>4s} {'RMS test: mm':>13s} {'deg':>6s} {'out':>4s} {'+ chi-square: mm':>17s} "
          f"{'deg':>6s} {'out':>4s}  views kept per camera (RMS test / + chi-square)")
    jitter = np.array([0.005, 0.020, 0.008, 0.008])
    totals = np.zeros((2, 2))
    for seed in range(seeds):
        rng = np.random.default_rng(100 + seed)
        cams = ring_of_cameras(rng)
        obj = grid_points()
        img, T = board_views(cams, obj, 80, rng, noise=0.15)
        v, w = rng.normal(0, 0.5, (80, 3)), rng.normal(0, 1.0, (80, 3))
        centre = obj.mean(axis=0)
        for c, cam in enumerate(cams):
            dt = rng.uniform(-1, 1, 80) * jitter[c]
            R = Rotation.from_rotvec(w * dt[:, None]).as_matrix() @ T[:, :3, :3]
            X = (np.einsum("fij,pj->fpi", R, obj - centre)
                 + (T[:, :3, :3] @ centre + T[:, :3, 3] + v * dt[:, None])[:, None])
            px = cam.project(X) + rng.normal(0, 0.15, X.shape[:-1] + (2,))
            img[c] = np.where(np.isfinite(img[c]), px, np.nan)
        init = [unposed_guess(c) for c in cams]
        row, kept = [], []
        for k, alpha in enumerate((None, 0.01)):
            r = bundle_adjust(init, img, obj, consistency_alpha=alpha)
            ce, ro = errors(r.cameras, cams)
            totals[k] += ce.mean(), ro.mean()
            row.append(f"{ce.mean():13.2f} {ro.mean():6.3f} {len(r.desynchronised):4d}")
            kept.append(" ".join(str(int(n)) for n in r.views_used))
        print(f"{seed:4d} {row[0]} {row[1]:>28s}  {kept[0]} / {kept[1]}")
    print(f"mean {totals[0, 0] / seeds:13.2f} {totals[0, 1] / seeds:6.3f}      "
          f"{totals[1, 0] / seeds:17.2f} {totals[1, 1] / seeds:6.3f}")


def consistency():
    """Caliscope's footage: the RMS test alone against the chi-square test of each view against
    its frame's other views (calibration.bundle.inconsistent_views)."""
    data = caliscope_views()
    if data is None:
        print("caliscope data not found; consistency comparison skipped")
        return
    board, initial, img = data
    print("\ncaliscope: views tested against the others' board pose; spacing over the views used")
    print(f"{'adjustment':34s} {'mean mm':>8s} {'std mm':>7s} {'max-min':>8s} {'frames':>6s} "
          f"{'RMS px cam_0..3':>20s} {'views cam_0..3':>15s} {'left out':>8s} {'time s':>7s}")
    for name, alpha in (("RMS test (default)", None), ("+ chi-square, alpha 0.01", 0.01)):
        t = time.perf_counter()
        r = bundle_adjust(list(initial), img, board.object_points, consistency_alpha=alpha)
        sec = time.perf_counter() - t
        use = np.isfinite(r.view_rms_px)
        m, sd, st, _ = spacing_mm(r.cameras, np.where(use[..., None, None], img, np.nan))
        print(f"{name:34s} {m:8.3f} {sd:7.3f} {st:8.3f} {int((use.sum(axis=0) >= 2).sum()):6d} "
              f"{' '.join(f'{x:.2f}' for x in r.rms_px):>20s} "
              f"{' '.join(str(int(n)) for n in r.views_used):>15s} {len(r.desynchronised):8d} "
              f"{sec:7.2f}")
        if alpha is None:
            plain = r
    desynchrony(plain, img, board.object_points)


def desynchrony(result, img, obj):
    """How far each camera's views are off the board pose the other cameras give, and the time
    offset along the board's motion that would explain it (caliscope's footage)."""
    import csv

    from calibration.bundle import board_pixels_jacobian, fit_board_poses, intrinsic_vector

    stamps = (ROOT.parent / "shared" / "data" / "caliscope_multicam" / "post_optimization"
              / "calibration" / "extrinsic" / "timestamps.csv")
    n_cams, n_frames = img.shape[:2]
    t = np.full((n_cams, n_frames), np.nan)
    with open(stamps) as fh:
        rows = list(csv.DictReader(fh))
    first = min(int(row["sync_index"]) for row in rows)          # video frame = sync - first
    for row in rows:
        t[int(row["cam_id"]), int(row["sync_index"]) - first] = float(row["frame_time"])
    t_frame = np.nanmedian(t, axis=0)
    use = np.isfinite(result.view_rms_px)
    ext = np.stack([np.r_[c.rotation, c.translation] for c in result.cameras])
    intr = np.stack([intrinsic_vector(c) for c in result.cameras])
    T = result.T_rig_board
    posed = np.isfinite(T[:, 0, 0])
    centroid = obj.mean(axis=0)
    boards = np.zeros((n_frames, 6))
    boards[posed, :3] = Rotation.from_matrix(T[posed, :3, :3]).as_rotvec()
    boards[posed, 3:] = T[posed, :3, 3] + T[posed, :3, :3] @ centroid
    velocity = np.full((n_frames, 6), np.nan)                    # pose change per second
    inner = np.flatnonzero(posed[:-2] & posed[2:]) + 1
    velocity[inner] = ((boards[inner + 1] - boards[inner - 1])
                       / (t_frame[inner + 1] - t_frame[inner - 1])[:, None])
    stamp_ms = 1e3 * np.nanstd(t - t_frame, axis=1)
    print(f"\ncaliscope views against the board pose of the other cameras (the RMS test's rig; "
          f"frames {1e3 * np.nanmedian(np.diff(t_frame)):.0f} ms apart)")
    print(f"{'camera':>6s} {'views':>5s} {'RMS px (median)':>16s} {'kept / left out':>16s} "
          f"{'offset ms (median, IQR)':>24s} {'RMS px after':>13s} {'stamps ms std':>14s} "
          f"{'resection px':>12s}")
    detected = np.isfinite(img[..., 0]).sum(axis=-1) >= 4
    for k in range(n_cams):
        others = use.copy()
        others[k] = False
        test = detected[k] & (others.sum(axis=0) >= 1) & np.isfinite(velocity[:, 0])
        b_k = fit_board_poses(ext, intr, obj - centroid, img, others, boards, test)
        rms, after, tau = [], [], []
        for f in np.flatnonzero(test):
            p0, J = board_pixels_jacobian(ext[k], intr[k], obj - centroid, b_k[f][None])
            seen = np.isfinite(img[k, f, :, 0])
            d = (img[k, f] - p0[0])[seen]
            g = (J[0] @ velocity[f])[seen]                       # pixels per second
            tau.append(np.sum(d * g) / np.sum(g * g))
            rms.append(np.sqrt(np.mean(np.sum(d * d, axis=1))))
            after.append(np.sqrt(np.mean(np.sum((d - tau[-1] * g) ** 2, axis=1))))
        rms, after, tau, kept = np.array(rms), np.array(after), 1e3 * np.array(tau), use[k, test]
        q1, q3 = np.percentile(tau, [25, 75])
        print(f"cam_{k:<2d} {test.sum():5d} {np.median(rms):16.2f} "
              f"{np.median(rms[kept]):7.2f} / {np.median(rms[~kept]) if (~kept).any() else np.nan:6.2f} "
              f"{np.median(tau):12.1f}, {q3 - q1:9.1f} {np.median(after):13.2f} {stamp_ms[k]:14.1f} "
              f"{resection_px(ext[k], intr[k], obj - centroid, img[k], b_k, test):11.2f}")


def resection_px(ext_c, intr_c, obj_c, img_c, boards, frames):
    """Median point error (px) of one camera re-fitted, pose and all nine intrinsics, to the
    board poses the other cameras give (soft_l1): what a better lens model could explain."""
    from scipy.optimize import least_squares

    from calibration.bundle import board_pixels

    uv = img_c[frames]
    seen = np.isfinite(uv[..., 0])

    def residual(p):
        return (board_pixels(p[:6], p[6:], obj_c, boards[frames]) - uv)[seen].ravel()

    fit = least_squares(residual, np.r_[ext_c, intr_c], loss="soft_l1", x_scale="jac")
    return float(np.median(np.hypot(*fit.fun.reshape(-1, 2).T)))


def rendered(folder=None, images=False):
    """A session from the project's renderer, calibrated as the pipeline does, against its truth.

    make_session(cameras=4, 1280 x 720, calibration_frames=60, seed=0: the demo session; mp4
    unless `images`),
    then calibrate_rig with its own intrinsics and the floor board in the adjustment
    (capture.app.pipeline.calibrate_session), compared with truth/calibration.toml in the lab
    frame. Also: the intrinsics prior weighed as if the detections had 1 px of noise (the
    previous default), the true intrinsics held fixed, and the board-only rig with the lab
    frame set afterwards (set_lab_frame). "noise" is the per-coordinate RMS of the corner
    detections against the truth's exact projections; the RMS columns are 2-D.
    """
    import tempfile

    from calibration.bundle import BundleError
    from calibration.rig_calibration import calibrate_rig, set_lab_frame
    from capture.app.session import load_session
    from synthetic_images.session import make_session

    tmp = None
    if folder is None:
        tmp = tempfile.TemporaryDirectory()
        folder = Path(tmp.name) / "session"
        make_session(folder, cameras=4, size=(1280, 720), frames=1, static_frames=1,
                     calibration_frames=60, seed=0, images=images, processes=2)
    folder = Path(folder)
    session = load_session(folder)
    truth = CameraRig.load(folder / "truth" / "calibration.toml")
    floor = {n: cv2.imread(str(p)) for n, p in session.floor_images().items()}
    sources = session.calibration_sources()
    board, floor_board = session.calibration_board, session.floor_board
    uv = np.load(folder / "truth" / "calibration" / "board.npz")["uv"]

    def lab_errors(rig):
        ce = np.array([1e3 * np.linalg.norm(e.center - t.center) for e, t in zip(rig, truth)])
        dz = np.array([1e3 * (e.center[2] - t.center[2]) for e, t in zip(rig, truth)])
        ro = np.array([np.rad2deg(Rotation.from_matrix(e.rotation_matrix @ t.rotation_matrix.T).magnitude())
                       for e, t in zip(rig, truth)])
        return ce, dz, ro

    t = time.perf_counter()
    rig, rep = calibrate_rig(sources, board, floor_views=floor, floor_board=floor_board)
    sec = time.perf_counter() - t
    own = rep.initial_cameras
    err = rep.image_points - uv
    noise = np.sqrt(np.nanmean(err ** 2, axis=(1, 2, 3)))
    media = "PNG" if session.document.get("session", {}).get("media") == "images" else "mp4"
    print(f"\nrendered session ({media}, {folder.name}): detection noise per coordinate "
          + " ".join(f"{v:.4f}" for v in noise) + f" px; estimated {rep.noise_px:.4f} px; "
          f"weakest board-only link {rep.weakest_link} view(s)")
    rows = [("joint floor, noise-weighted prior", rig, rep, sec)]
    for label, kw in (("joint floor, prior at 1 px (previous)", {"noise_px": 1.0}),
                      ("joint floor, true intrinsics fixed", {"refine_intrinsics": False})):
        cams = list(truth) if "true" in label else own
        t = time.perf_counter()
        r, p = calibrate_rig(sources, board, cams, floor_views=floor, floor_board=floor_board, **kw)
        rows.append((label, r, p, time.perf_counter() - t))
    t = time.perf_counter()
    try:
        alone, p = calibrate_rig(sources, board, own)
        rows.append(("board only, then set_lab_frame", set_lab_frame(alone, floor, floor_board), p,
                     time.perf_counter() - t))
    except BundleError as exc:
        print(f"board only: {exc}")
    print(f"{'adjustment':40s} {'centre mm (per camera)':>26s} {'lab dZ mm':>26s} "
          f"{'rotation deg':>26s} {'RMS px':>24s} {'s':>5s}")
    for label, r, p, sec in rows:
        ce, dz, ro = lab_errors(r)
        rms = [p.per_camera_rms_px[n] for n in r.names]
        print(f"{label:40s} {' '.join(f'{v:6.2f}' for v in ce):>26s} "
              f"{' '.join(f'{v:+6.2f}' for v in dz):>26s} {' '.join(f'{v:6.3f}' for v in ro):>26s} "
              f"{' '.join(f'{v:.4f}' for v in rms):>24s} {sec:5.1f}")
    if tmp is not None:
        tmp.cleanup()


def main(argv=None) -> int:
    """Run the benchmark parts named on the command line; 0 when done."""
    parser = argparse.ArgumentParser(
        description="Rig calibration: markerlab's bundle adjustment against OpenCV's "
                    "cv2.calibrateMultiview (module docstring: what each part measures).")
    parser.add_argument("part", nargs="?", default="all",
                        choices=("all", "synthetic", "wand", "real", "rendered", "desynchronised"))
    parser.add_argument("arg", nargs="?", help="rendered: a session folder to use instead of "
                        "rendering one; desynchronised: the number of seeds (8)")
    args = parser.parse_args(argv)
    print(f"OpenCV {cv2.__version__}, numpy {np.__version__}")
    if args.part == "rendered":
        rendered(args.arg)
    elif args.part == "desynchronised":
        desynchronised(8 if args.arg is None else int(args.arg))
        consistency()
    else:
        parts = {"synthetic": synthetic, "wand": wand, "real": real, "rendered": rendered}
        for name, run in parts.items():
            if args.part in ("all", name):
                run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
