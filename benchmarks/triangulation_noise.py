"""Per-camera pixel noise in capture.triangulate: measured, weighted, estimated.

Run from the project root:

    python -m benchmarks.triangulation_noise [all | caliscope | synthetic | rendered FOLDER]

caliscope: caliscope's real 4-webcam recording (../shared/data/caliscope_multicam,
post_optimization: 57 frames of an inverted ChArUco board of 54.0 mm squares). The board's
corners are detected by OpenCV itself (CharucoDetector, marker corners refined with
CORNER_REFINE_SUBPIX, on 255 - grey), independently of markerlab's detector; the rig is
calibrated by ``calibrate_rig`` from the four videos alone; the corners of every frame are
triangulated from all four cameras with: 0.5 px for every camera (what triangulate assumed
before), each camera's calibrated noise (``pixel_noise=None``), the noise estimated from the
corners (``pixel_noise="estimate"``), 0.5 px with cam_1 (the camera out of step) left out,
and through caliscope's own calibration (camera_array.toml, 0.5 px). Reported: the spacing of
adjacent corners (printed 54.0 mm), mean and SD, over the pairs whose two corners are seen by
3 or more cameras (753) and over all pairs.

synthetic: 4 cameras (1280x720, 2.5-4 m from a 1.6 m cube of points), Gaussian pixel noise
0.3 px in three cameras and 1.2 px (4x) in the fourth, 20,000 points: the estimated noise, the
RMS 3D error against the truth with equal weights, the estimated weights, the true weights and
the noisy camera left out, and each coordinate's error over the sigma its covariance predicts.

rendered FOLDER: a session from ``markerlab synth`` (e.g. ``--noise cam_02=24``): the trial
"walking" detected as the pipeline does, triangulated with the true cameras and with the
calibrated ones; each camera's detection error against the truth's exact projections, the
estimated noise, the marker RMS error and the normalised error, with and without the
noisiest camera.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibration.camera import Camera  # noqa: E402
from calibration.rig import CameraRig  # noqa: E402
from capture.triangulation import triangulate  # noqa: E402

CALISCOPE = ROOT.parent / "shared" / "data" / "caliscope_multicam" / "post_optimization"
#: Adjacent corners of the 3 x 4 inner-corner grid (ids row-major, 3 per row).
PAIRS = np.array([(i, i + 1) for i in range(12) if i % 3 != 2] + [(i, i + 3) for i in range(9)])


def opencv_corners(names) -> np.ndarray:
    """OpenCV's ChArUco corners (n_cams, n_frames, 12, 2) of caliscope's videos, NaN = not found."""
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000)
    board = cv2.aruco.CharucoBoard((4, 5), 0.054, 0.0405, dictionary)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.CharucoDetector(board, cv2.aruco.CharucoParameters(), params)
    out = []
    for name in names:
        cap = cv2.VideoCapture(str(CALISCOPE / "calibration" / "extrinsic" / f"{name}.mp4"))
        frames = []
        while True:
            ok, image = cap.read()
            if not ok:
                break
            corners, ids, _, _ = detector.detectBoard(255 - cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
            px = np.full((12, 2), np.nan)
            if ids is not None and len(ids):
                px[np.ravel(ids)] = np.asarray(corners).reshape(-1, 2)
            frames.append(px)
        cap.release()
        out.append(np.stack(frames))
    return np.stack(out)


def caliscope() -> None:
    from calibration.boards import CharucoBoard
    from calibration.rig_calibration import calibrate_rig

    if not CALISCOPE.is_dir():
        print("caliscope data not found; skipped")
        return
    theirs = CameraRig.load(CALISCOPE / "camera_array.toml")
    names = theirs.names
    corners = opencv_corners(names)
    board = CharucoBoard((4, 5), 0.054, 0.0405, "DICT_4X4_1000", inverted=True)
    videos = {n: CALISCOPE / "calibration" / "extrinsic" / f"{n}.mp4" for n in names}
    t = time.perf_counter()
    rig, report = calibrate_rig(videos, board)
    seconds = time.perf_counter() - t
    seen = np.isfinite(corners[..., 0]).sum(axis=0)
    three = (seen[:, PAIRS[:, 0]] >= 3) & (seen[:, PAIRS[:, 1]] >= 3)
    without = corners.copy()
    without[names.index("cam_1")] = np.nan
    print(f"\ncaliscope post_optimization: OpenCV corners {np.isfinite(corners[..., 0]).sum()} "
          f"views; calibrate_rig from the videos ({seconds:.0f} s); {three.sum()} adjacent pairs "
          "with both corners seen by >= 3 cameras")
    print("calibrated pixel noise (Camera.pixel_noise): "
          + ", ".join(f"{c.name} {c.pixel_noise:.3f}" for c in rig) + " px")
    rows = [("0.5 px every camera (before)", rig, corners, 0.5),
            ("calibrated noise (pixel_noise=None)", rig, corners, None),
            ("estimated (pixel_noise=\"estimate\")", rig, corners, "estimate"),
            ("0.5 px, cam_1 left out", rig, without, 0.5),
            ("caliscope's calibration, 0.5 px", theirs, corners, 0.5)]
    print(f"{'triangulation':38s} {'>=3 cams: mean mm':>17s} {'SD':>6s} {'all pairs: mean':>15s} "
          f"{'SD':>6s} {'s':>6s}  noise px (cam_0..3)")
    for label, r, obs, noise in rows:
        t = time.perf_counter()
        tri = triangulate(r, obs, pixel_noise=noise)
        sec = time.perf_counter() - t
        s = 1e3 * np.linalg.norm(tri.points[:, PAIRS[:, 0]] - tri.points[:, PAIRS[:, 1]], axis=-1)
        a = s[np.isfinite(s)]
        print(f"{label:38s} {s[three].mean():17.3f} {s[three].std():6.3f} {a.mean():15.3f} "
              f"{a.std():6.3f} {sec:6.2f}  " + " ".join(f"{v:.3f}" for v in tri.pixel_noise))


def _rms_mm(points, truth):
    ok = np.isfinite(points[..., 0])
    return 1e3 * np.sqrt(np.mean(np.sum((points[ok] - truth[ok]) ** 2, axis=-1))), int(ok.sum())


def _z_rms(tri, truth):
    ok = np.isfinite(tri.points[..., 0])
    z = (tri.points[ok] - truth[ok]) / np.sqrt(np.diagonal(tri.covariance[ok], axis1=-2, axis2=-1))
    return float(np.sqrt(np.mean(z ** 2)))


def synthetic(seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(4):
        a = 2 * np.pi * i / 4 + rng.uniform(-0.3, 0.3)
        r = rng.uniform(2.5, 4.0)
        f = rng.uniform(800, 1200)
        cams.append(Camera.look_at(f"cam_{i:02d}", (1280, 720), [[f, 0, 640], [0, f, 360], [0, 0, 1]],
                                   [r * np.cos(a), r * np.sin(a), rng.uniform(1.5, 2.5)],
                                   [0.0, 0.0, 1.0], distortion=[-0.2, 0.05, 0.0, 0.0, 0.0]))
    rig = CameraRig(cams)
    noise = np.array([0.3, 0.3, 1.2, 0.3])
    p = rng.uniform([-0.8, -0.8, 0.2], [0.8, 0.8, 1.8], (20_000, 3))
    obs = rig.project(p) + rng.normal(0.0, 1.0, (4, len(p), 2)) * noise[:, None, None]
    without = obs.copy()
    without[2] = np.nan
    print("\nsynthetic: 4 cameras, 20,000 points, pixel noise 0.3 0.3 1.2 0.3 px (cam_02 4x)")
    print(f"{'triangulation':34s} {'RMS 3D mm':>9s} {'error/sigma RMS':>15s} {'s':>6s}  noise px")
    for label, o, kw in (("0.3 px every camera", obs, {"pixel_noise": 0.3}),
                         ("estimated", obs, {"pixel_noise": "estimate"}),
                         ("true noise", obs, {"pixel_noise": noise}),
                         ("cam_02 left out, 0.3 px", without, {"pixel_noise": 0.3})):
        t = time.perf_counter()
        tri = triangulate(rig, o, **kw)
        sec = time.perf_counter() - t
        print(f"{label:34s} {_rms_mm(tri.points, p)[0]:9.3f} {_z_rms(tri, p):15.3f} {sec:6.2f}  "
              + " ".join(f"{v:.3f}" for v in tri.pixel_noise))


def rendered(folder: Path) -> None:
    import cv2

    from calibration.rig_calibration import calibrate_rig
    from capture.app.session import load_session
    from capture.trial_detection import detect_trial
    from synthetic_images.truth import read_markers, read_projections

    session = load_session(folder)
    truth_rig = CameraRig.load(folder / "truth" / "calibration.toml")
    floor = {n: cv2.imread(str(p)) for n, p in session.floor_images().items()}
    rig, _ = calibrate_rig(session.calibration_sources(), session.calibration_board,
                           floor_views=floor, floor_board=session.floor_board)
    rig = CameraRig([rig[n] for n in session.cameras])
    det = detect_trial(session.trial_sources("walking"), session.worn(session.marker_set, "walking"),
                       session.dictionary, cameras=rig, progress=False, n_workers=1)
    labels, true = read_markers(folder / "truth" / "walking" / "markers.csv")
    truth = true[:, [labels.index(lab) for lab in det.labels]]
    proj = read_projections(folder / "truth" / "walking" / "projections.npz")
    uv = proj["uv"][:, :, [list(proj["labels"]).index(lab) for lab in det.labels]]
    obs = det.observations
    err = obs - uv
    px = [np.sqrt(np.nanmean(err[c] ** 2)) for c in range(len(rig))]
    noisiest = int(np.argmax(px))
    print(f"\nrendered session {folder}: detection error per coordinate against the truth "
          + " ".join(f"{v:.3f}" for v in px) + f" px; views per point "
          f"{np.bincount(np.isfinite(obs[..., 0]).sum(axis=0).ravel())}")
    without = obs.copy()
    without[noisiest] = np.nan
    lab = rig[0].lab_frame_covariance
    if lab is not None:
        print("lab frame from the floor views: sd rotation "
              + " ".join(f"{v:.4f}" for v in np.degrees(np.sqrt(np.diag(lab)[:3])))
              + " deg, translation " + " ".join(f"{v:.3f}" for v in 1e3 * np.sqrt(np.diag(lab)[3:]))
              + " mm")
    print(f"{'cameras':12s} {'triangulation':30s} {'samples':>7s} {'RMS mm':>7s} "
          f"{'error/sigma RMS':>15s}  noise px")
    for rig_label, r in (("true", truth_rig), ("calibrated", rig)):
        rows = [("0.5 px every camera", obs, 0.5, True), ("estimated", obs, "estimate", True),
                (f"{r.names[noisiest]} left out, estimated", without, "estimate", True)]
        if r is rig:
            rows.insert(2, ("estimated, lab frame left out", obs, "estimate", False))
        for label, o, noise, lab in rows:
            tri = triangulate(r, o, pixel_noise=noise, lab_frame=lab)
            rms, n = _rms_mm(tri.points, truth)
            print(f"{rig_label:12s} {label:30s} {n:7d} {rms:7.3f} {_z_rms(tri, truth):15.3f}  "
                  + " ".join(f"{v:.3f}" for v in tri.pixel_noise))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("part", nargs="?", default="all",
                        choices=("all", "caliscope", "synthetic", "rendered"))
    parser.add_argument("folder", nargs="?", type=Path, help="rendered: the session folder")
    args = parser.parse_args(argv)
    if args.part in ("all", "synthetic"):
        synthetic()
    if args.part in ("all", "caliscope"):
        caliscope()
    if args.part == "rendered":
        if args.folder is None:
            parser.error("rendered needs a session folder (markerlab synth FOLDER ...)")
        rendered(args.folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())
