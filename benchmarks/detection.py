"""Detection benchmarks: corner refinement cost, whole-trial pipeline overhead and parallel speed-up.

1. Corner refinement on one rendered 1280x720 frame with 16 tags (30-70 px):
   edge fitting (capture.edges) against OpenCV's CORNER_REFINE_SUBPIX step, measured both as
   the difference detectMarkers(SUBPIX) - detectMarkers(NONE) and as the bare cornerSubPix
   calls with OpenCV's window rule (what the SUBPIX step runs).
2. Whole trial: a rendered 4-camera trial (MJPG videos, 1280x720, 12 moving tags) detected by
   capture.trial_detection.detect_trial against bare decoding + ArucoDetector.detectMarkers on the
   same frames, one OpenCV thread each; then the pipeline with 2 worker processes against 1.

Run:  python -m benchmarks.detection [--frames 240] [--refine-only] [--compare REV]
(``--compare REV`` also times capture/edges.py as it was at git revision REV.)
Every ratio is against a baseline run in the same process.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import timeit
from pathlib import Path

import cv2
import numpy as np

from calibration.camera import Camera
from capture.detection import default_parameters
from capture.edges import refine_tag_corners
from capture.sources import MultiCameraSource
from capture.trial_detection import TrackingSettings, detect_trial
from synthetic_images.exact import homography_to, random_tag_corners, render_tags, tag_bits

DICT = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)


def _best(f, number, repeat=7):
    return min(timeit.repeat(f, number=number, repeat=repeat)) / number


#: The lens of the distorted refinement image: a wide webcam-like barrel lens (corners of the
#: 1280 x 720 image displaced by about 40 px).
LENS = Camera("lens", (1280, 720), [[1000.0, 0, 640], [0, 1000, 360], [0, 0, 1]],
              [-0.25, 0.08, 0.0005, -0.0005, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])


def _lens_from_plane(xy):
    xy = np.asarray(xy, np.float64)
    return LENS.project(np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1))


def refinement_image(lens: bool = False):
    """16 tags 30-70 px on a 1280x720 frame, optionally seen through LENS (the same tags' pixel
    layout, each tag's sides then curved by the lens)."""
    rng = np.random.default_rng(1)
    tags = []
    for i in range(16):
        centre = (120 + (i % 4) * 300, 100 + (i // 4) * 170)
        H = homography_to(random_tag_corners(rng, centre, rng.uniform(30, 70)))
        if lens:                       # pixel layout -> plane coordinates of an undistorted view
            K_inv = np.linalg.inv(LENS.matrix)
            H = K_inv @ H
        tags.append((tag_bits(DICT, i), H))
    if lens:
        img = render_tags((1280, 720), tags, supersample=2, to_plane=LENS.undistort,
                          from_plane=_lens_from_plane)
    else:
        img = render_tags((1280, 720), tags, supersample=4)
    return np.clip(np.rint(img * 0.75 + 30 + rng.normal(0, 2, img.shape)), 0, 255).astype(np.uint8)


def refinement_cost(old=None, lens: bool = False) -> dict:
    """Best times of each refinement; `old`: capture.edges at another revision, timed too;
    `lens`: on the image seen through LENS, the edge fit given that camera."""
    cv2.setNumThreads(1)
    img = refinement_image(lens)
    camera = LENS if lens else None
    p_none = cv2.aruco.DetectorParameters()
    p_sub = cv2.aruco.DetectorParameters()
    p_sub.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    d_none = cv2.aruco.ArucoDetector(DICT, p_none)
    d_sub = cv2.aruco.ArucoDetector(DICT, p_sub)
    corners, ids, _ = d_none.detectMarkers(img)
    raw = np.asarray(corners, np.float64).reshape(-1, 4, 2)
    # OpenCV's window rule for the SUBPIX step (aruco_detector.cpp): per marker
    # win = min(cornerRefinementWinSize, max(1, round(relativeCornerRefinmentWinSize * module)))
    module = np.linalg.norm(raw - np.roll(raw, -1, 1), axis=-1).sum(-1) / (4 * (DICT.markerSize + 2))
    win = np.minimum(p_sub.cornerRefinementWinSize,
                     np.maximum(1, np.rint(p_sub.relativeCornerRefinmentWinSize * module))).astype(int)
    groups = [(int(w), raw[win == w].reshape(-1, 1, 2).astype(np.float32)) for w in np.unique(win)]
    crit = (cv2.TERM_CRITERIA_MAX_ITER | cv2.TERM_CRITERIA_EPS, p_sub.cornerRefinementMaxIterations,
            p_sub.cornerRefinementMinAccuracy)

    def subpix():
        for w, pts in groups:
            cv2.cornerSubPix(img, pts.copy(), (w, w), (-1, -1), crit)

    def edges():
        return refine_tag_corners(img, raw, DICT.markerSize, camera=camera)

    def edges_old():
        return old.refine_tag_corners(img, raw, DICT.markerSize, camera=camera)

    edges()                                    # compile / load the kernel
    dev_old = np.nan
    if old is not None:
        dev_old = np.abs(edges_old() - edges()).max()
    t_sub = t_edges = t_old = t_det_none = t_det_sub = np.inf
    for _ in range(15):                        # interleaved, best of each (shared machine)
        t_sub = min(t_sub, _best(subpix, 50, 1))
        t_edges = min(t_edges, _best(edges, 50, 1))
        if old is not None:
            t_old = min(t_old, _best(edges_old, 50, 1))
        t_det_none = min(t_det_none, _best(lambda: d_none.detectMarkers(img), 5, 1))
        t_det_sub = min(t_det_sub, _best(lambda: d_sub.detectMarkers(img), 5, 1))
    return {"n_tags": len(raw), "cornerSubPix": t_sub, "detect_none": t_det_none, "detect_subpix": t_det_sub,
            "edges": t_edges, "edges_old": t_old, "old_deviation_px": dev_old}


def render_trial(folder: Path, n_frames: int, n_cams: int = 4, size=(1280, 720), n_tags: int = 12) -> list[Path]:
    """MJPG videos of tags moving smoothly; 40 distinct renders per camera played back and forth."""
    rng = np.random.default_rng(7)
    n_unique = min(40, n_frames)
    paths = []
    for c in range(n_cams):
        base = [(tag_bits(DICT, k), random_tag_corners(rng, (140 + (k % 4) * 330, 130 + (k // 4) * 220),
                                                          rng.uniform(35, 60), tilt=0.4))
                for k in range(n_tags)]
        renders = []
        for t in range(n_unique):
            tags = []
            for k, (bits, corners) in enumerate(base):
                ang = 0.01 * t * (1 + k % 3)
                R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
                centre = corners.mean(0)
                moved = (corners - centre) @ R.T + centre + [2.0 * t, (c - 1.5) * 0.7 * t]
                tags.append((bits, homography_to(moved)))
            img = render_tags(size, tags, supersample=2) * 0.8 + 25
            img = np.clip(np.rint(img + rng.normal(0, 2, img.shape)), 0, 255).astype(np.uint8)
            renders.append(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
        path = folder / f"cam_{c}.avi"
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, size)
        cycle = list(range(n_unique)) + list(range(n_unique - 2, 0, -1))
        for i in range(n_frames):
            w.write(renders[cycle[i % len(cycle)]])
        w.release()
        paths.append(path)
    return paths


def bare(paths) -> float:
    """Decode every frame and run ArucoDetector.detectMarkers (no refinement; the pipeline's
    decoding parameters), one thread."""
    cv2.setNumThreads(1)
    det = cv2.aruco.ArucoDetector(DICT, default_parameters())
    t0 = time.perf_counter()
    n = 0
    for p in paths:
        cap = cv2.VideoCapture(str(p))
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            det.detectMarkers(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
            n += 1
        cap.release()
    return time.perf_counter() - t0


def pipeline(paths, n_workers, tracking=True) -> tuple[float, object]:
    sources = MultiCameraSource({p.stem: p for p in paths})
    marker_set = {f"T{k}": k for k in range(12)}
    t0 = time.perf_counter()
    res = detect_trial(sources, marker_set, "DICT_6X6_250", n_workers=n_workers, progress=False,
                       tracking=TrackingSettings(enabled=tracking))
    return time.perf_counter() - t0, res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=240, help="frames per camera")
    ap.add_argument("--refine-only", action="store_true", help="only the corner refinement cost")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds")
    ap.add_argument("--compare", metavar="REV", help="also time capture/edges.py at this git revision")
    args = ap.parse_args(argv)

    old = None
    if args.compare:
        from benchmarks.revision import module_at
        old = module_at(args.compare, "capture/edges.py")
    for lens in (False, True):
        r = refinement_cost(old, lens)
        step = r["detect_subpix"] - r["detect_none"]
        print(f"[refinement] {r['n_tags']} tags, 1280x720, one thread"
              + (", through a barrel lens (k1 -0.25), edge fit given the camera" if lens else ""))
        print(f"  detectMarkers NONE           {r['detect_none'] * 1e3:8.3f} ms")
        print(f"  detectMarkers SUBPIX         {r['detect_subpix'] * 1e3:8.3f} ms  (SUBPIX step {step * 1e3:.3f} ms)")
        print(f"  cornerSubPix, OpenCV windows {r['cornerSubPix'] * 1e3:8.3f} ms")
        print(f"  edge fit (capture.edges)     {r['edges'] * 1e3:8.3f} ms")
        print(f"  edge fit / cornerSubPix      {r['edges'] / r['cornerSubPix']:8.2f} x")
        print(f"  edge fit / detectMarkers     {r['edges'] / r['detect_none']:8.3f} x")
        if old is not None:
            print(f"  edge fit at {args.compare:<16} {r['edges_old'] * 1e3:8.3f} ms  "
                  f"({r['edges_old'] / r['cornerSubPix']:.2f} x cornerSubPix; ours / it "
                  f"{r['edges'] / r['edges_old']:.3f}; corners within {r['old_deviation_px']:.1e} px)")
    if args.refine_only:
        return 0

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        paths = render_trial(Path(tmp), args.frames)
        print(f"[trial] 4 cameras x {args.frames} frames 1280x720, 12 tags (rendered in {time.perf_counter() - t0:.0f} s)")
        t0 = time.perf_counter()
        _, res2 = pipeline(paths, 2)               # starts the worker server once
        t_two_first = time.perf_counter() - t0
        wall = {k: [] for k in ("bare", "full", "one", "two")}
        cpu = {k: [] for k in ("bare", "full", "one")}
        for _ in range(args.rounds):           # interleaved rounds, best of each (shared machine)
            for key, fn in (("bare", lambda: bare(paths)), ("full", lambda: pipeline(paths, 1, False)),
                            ("one", lambda: pipeline(paths, 1)), ("two", lambda: pipeline(paths, 2))):
                w0, c0 = time.perf_counter(), time.process_time()
                out = fn()
                wall[key].append(time.perf_counter() - w0)
                if key in cpu:
                    cpu[key].append(time.process_time() - c0)
                if key == "one":
                    res1 = out[1]
                if key == "two":
                    worker_cpu = sum(d.cpu_seconds for d in out[1].per_camera.values())
        b = {k: min(v) for k, v in wall.items()}
        c = {k: min(v) for k, v in cpu.items()}
        seen = np.isfinite(res1.observations[..., 0]).mean()
        same = np.array_equal(res1.observations, res2.observations, equal_nan=True)
        n_full = sum(d.n_full for d in res1.per_camera.values())
        total = 4 * args.frames
        print(f"  (best of {args.rounds} interleaved rounds; wall s / this process's CPU s)")
        print(f"  bare decode + detectMarkers     {b['bare']:6.2f} / {c['bare']:6.2f}  "
              f"({c['bare'] / total * 1e3:.2f} ms CPU per frame)")
        print(f"  detect_trial, no tracking       {b['full']:6.2f} / {c['full']:6.2f}  (every frame in full, edge-fitted)")
        print(f"  detect_trial, tracking, 1 proc  {b['one']:6.2f} / {c['one']:6.2f}  ({n_full} of {total} frames "
              f"searched in full, {seen:.1%} of points seen)")
        print(f"  detect_trial, tracking, 2 procs {b['two']:6.2f} s wall (first call {t_two_first:.2f} s with "
              f"worker start-up; same observations: {same})")
        print(f"  overhead over bare, no tracking {(c['full'] / c['bare'] - 1) * 100:+6.1f} % CPU, "
              f"{(b['full'] / b['bare'] - 1) * 100:+6.1f} % wall")
        print(f"  overhead over bare, tracking    {(c['one'] / c['bare'] - 1) * 100:+6.1f} % CPU, "
              f"{(b['one'] / b['bare'] - 1) * 100:+6.1f} % wall")
        print(f"  2 processes vs 1                {b['one'] / b['two']:6.2f} x wall")
        print(f"  CPU-limited estimate on 2 free cores: {c['one'] / (worker_cpu / 2):.2f} x  (1-process CPU over "
              f"half the workers' CPU, {worker_cpu:.2f} s)")
        print(f"  load average during the run    {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    sys.exit(main())
