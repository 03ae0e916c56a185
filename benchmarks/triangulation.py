"""Speed and accuracy of capture.triangulate against a per-point DLT loop and aniposelib.

Run from the project root:

    python -m benchmarks.triangulation [--points 100000] [--loop-points 5000] [--compare REV]

The process pins itself to one CPU and limits BLAS/XLA threads to one (environment and
threadpoolctl), so every method runs on one core; rates are points per second of process CPU
time (best of five runs), which other jobs sharing the machine disturb less than wall-clock
time. ``--compare REV`` also times capture/triangulation.py as it was at git revision REV,
interleaved run by run with the current one so that both see the same load. Synthetic rigs (4 and 8 cameras, 1280x720, 5-coefficient lens distortion, 2.5-4 m from
a 1.6 x 1.6 x 1.6 m volume) see random points with 0.5 px Gaussian noise. Reported per method:
points per second, the ratio to the per-point loop and to ours, and the RMS 3D error against
the Cramér-Rao bound sqrt(mean trace(cov)) of that noise. The per-point loop (undistortion with
cv2.undistortPoints to convergence, then an SVD per point, the textbook DLT) is timed on a
subset and its rate extrapolated; aniposelib (CameraGroup.triangulate: cv2 undistortion and a
jax-vectorised SVD DLT, no refinement) is run when it is installed.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

import argparse  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from benchmarks.revision import ROOT, module_at  # noqa: E402
from calibration.camera import Camera  # noqa: E402
from calibration.rig import CameraRig  # noqa: E402
from capture.triangulation import triangulate  # noqa: E402

NOISE_PX = 0.5
CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)


def make_rig(n_cams: int, seed: int = 0) -> CameraRig:
    rng = np.random.default_rng(seed)
    cameras = []
    for i in range(n_cams):
        a = 2 * np.pi * i / n_cams + rng.uniform(-0.2, 0.2)
        r = rng.uniform(2.5, 4.0)
        f = rng.uniform(800, 1200)
        K = [[f, 0, 640 + rng.uniform(-15, 15)], [0, f, 360 + rng.uniform(-10, 10)], [0, 0, 1]]
        dist = [rng.uniform(-0.3, 0.1), rng.uniform(-0.05, 0.1), rng.normal(0, 1e-3),
                rng.normal(0, 1e-3), rng.uniform(-0.02, 0.05)]
        eye = [r * np.cos(a), r * np.sin(a), rng.uniform(1.5, 2.5)]
        cameras.append(Camera.look_at(f"cam_{i:02d}", (1280, 720), K, eye, [0, 0, 1.0],
                                      distortion=dist))
    return CameraRig(cameras)


def best_time(fn, repeat=5):
    """Best process CPU time of `repeat` runs (robust when other jobs share the machine; the
    BLAS/XLA threads are limited to one, so CPU time is one core's time), and the result."""
    (best,), (out,) = best_times([fn], repeat)
    return best, out


def best_times(fns, repeat=5):
    """:func:`best_time` of several functions, run in turn in each round (same load)."""
    best = [np.inf] * len(fns)
    outs = [None] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t = time.process_time()
            outs[i] = fn()
            best[i] = min(best[i], time.process_time() - t)
    return best, outs


def triangulation_at(rev: str):
    """capture.triangulation as it was at git revision `rev`, as a separate module; at the
    revisions that have capture/triangulation_kernels.py, with those kernels (the old module
    imports them as capture.triangulation_kernels, which is theirs while it loads)."""
    kernels_path = "capture/triangulation_kernels.py"
    listed = subprocess.run(["git", "ls-tree", "--name-only", rev, kernels_path], cwd=ROOT,
                            capture_output=True, text=True, check=True).stdout
    if not listed.strip():
        return module_at(rev, "capture/triangulation.py")
    import capture
    import capture.triangulation_kernels as current

    name = "capture.triangulation_kernels"
    sys.modules[name] = capture.triangulation_kernels = module_at(rev, kernels_path)
    try:
        return module_at(rev, "capture/triangulation.py")
    finally:
        sys.modules[name] = capture.triangulation_kernels = current


def per_point_dlt(rig: CameraRig, obs: np.ndarray) -> np.ndarray:
    """Baseline: undistort (OpenCV, to convergence), then one SVD DLT per point."""
    xy = np.stack([cv2.undistortPoints(np.ascontiguousarray(obs[c]).reshape(-1, 1, 2),
                                       cam.matrix, cam.distortion, criteria=CRITERIA).reshape(-1, 2)
                   for c, cam in enumerate(rig)])
    P = np.stack([cam.T_cam_lab[:3] for cam in rig])
    out = np.full((obs.shape[1], 3), np.nan)
    for i in range(obs.shape[1]):
        seen = np.isfinite(xy[:, i, 0])
        if seen.sum() < 2:
            continue
        x = xy[seen, i]
        Ps = P[seen]
        A = np.concatenate([x[:, :1] * Ps[:, 2] - Ps[:, 0], x[:, 1:] * Ps[:, 2] - Ps[:, 1]])
        X = np.linalg.svd(A)[2][-1]
        out[i] = X[:3] / X[3]
    return out


def aniposelib_group(rig: CameraRig):
    try:
        from aniposelib.cameras import CameraGroup
    except ImportError:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        path = rig.save(Path(tmp) / "calibration.toml")
        return CameraGroup.load(str(path))


def rms(a, b):
    return float(np.sqrt(np.nanmean(np.sum((a - b) ** 2, axis=-1))))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--loop-points", type=int, default=5_000)
    parser.add_argument("--compare", metavar="REV", help="also time triangulate at this git revision")
    args = parser.parse_args(argv)
    with threadpool_limits(1):
        return run(args)


def run(args) -> int:
    old = triangulation_at(args.compare) if args.compare else None
    n = args.points
    print(f"# triangulation benchmark: {n} points, {NOISE_PX} px noise, one core "
          f"(cpu {sorted(os.sched_getaffinity(0))}), numpy {np.__version__}, cv2 {cv2.__version__}, "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cpus")
    print("| cameras | method | points/s (CPU) | vs per-point loop | vs ours | RMS 3D error (mm) | "
          "error / CRB |")
    print("|---|---|---|---|---|---|---|")
    for n_cams in (4, 8):
        rig = make_rig(n_cams)
        rng = np.random.default_rng(n_cams)
        p = rng.uniform([-0.8, -0.8, 0.2], [0.8, 0.8, 1.8], (n, 3))
        obs = rig.project(p) + rng.normal(0, NOISE_PX, (n_cams, n, 2))

        triangulate(rig, obs[:, :1000])                                   # warm the caches
        fns = [lambda rig=rig, obs=obs: triangulate(rig, obs, pixel_noise=NOISE_PX)]
        if old is not None:
            old.triangulate(rig, obs[:, :1000])
            fns.append(lambda rig=rig, obs=obs: old.triangulate(rig, obs, pixel_noise=NOISE_PX))
        times, outs = best_times(fns)
        t_ours, res = times[0], outs[0]
        bound = float(np.sqrt(np.mean(np.trace(res.covariance, axis1=-2, axis2=-1))))
        m = args.loop_points
        t_loop, loop = best_time(lambda rig=rig, sub=obs[:, :m]: per_point_dlt(rig, sub))
        rate_loop = m / t_loop
        rate_ours = n / t_ours
        t_tight, tight = best_time(lambda rig=rig, obs=obs: triangulate(rig, obs, pixel_noise=NOISE_PX,
                                                                       tol_px=1e-9))
        dev = float(np.max(np.linalg.norm(tight.points - res.points, axis=-1)))
        rows = [("ours: triangulate (DLT + Gauss-Newton + outlier check), tol_px 1e-3", rate_ours,
                 rms(res.points, p)),
                (f"ours with tol_px 1e-9 (default is max {dev * 1e9:.1f} nm from it)", n / t_tight,
                 rms(tight.points, p)),
                (f"per-point SVD DLT loop ({m} points)", rate_loop, rms(loop, p[:m]))]
        if old is not None:
            dev_old = float(np.max(np.linalg.norm(outs[1].points - res.points, axis=-1)))
            rows.insert(1, (f"ours at {args.compare} (max {dev_old * 1e9:.1f} nm from ours)",
                            n / times[1], rms(outs[1].points, p)))
        group = aniposelib_group(rig)
        if group is not None:
            group.triangulate(obs[:, :n].copy(), progress=False)         # jit compile
            t_ani, ani = best_time(lambda group=group, obs=obs: group.triangulate(obs.copy(),
                                                                              progress=False))
            rows.append(("aniposelib CameraGroup.triangulate", n / t_ani, rms(ani, p)))
        else:
            rows.append(("aniposelib (not installed: skipped)", np.nan, np.nan))
        for name, rate, err in rows:
            print(f"| {n_cams} | {name} | {rate:,.0f} | {rate / rate_loop:.1f}x | "
                  f"{rate / rate_ours:.2f}x | {err * 1000:.4f} | {err / bound:.4f} |")
        print(f"| {n_cams} | Cramér-Rao bound sqrt(mean trace cov) | | | | {bound * 1000:.4f} | 1 |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
