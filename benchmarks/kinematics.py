"""Speed of the kinematics core against a per-frame Python loop, in the same run.

    python -m benchmarks.kinematics [--frames 100000] [--loop-frames 100000]

Times, for one trial of `--frames` frames:

* joint angles (body Z-X-Y of a distal frame in a proximal one) with
  ``kinematics.joints.joint_angles``, against a loop doing ``np.linalg.inv`` and
  ``scipy.spatial.transform.Rotation.as_euler`` frame by frame;
* the least-squares pose of a 4-marker cluster with ``kinematics.frames.fit_pose``
  (complete data, and with 10 % of the markers missing), against a loop doing the
  per-frame SVD fit (Söderkvist & Wedin 1993) with numpy, and (complete data) against
  the same fit done with one batched ``np.linalg.svd`` call.

The loop runs on `--loop-frames` frames (all of them by default) and its time is
scaled to `--frames` if fewer. The vectorised times are the best of 3 runs (wall clock,
with the process CPU time of that run, which a busy shared machine inflates less).
Both results are compared to show that they compute the same thing.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
from scipy.spatial.transform import Rotation

from kinematics import angles, frames, joints, transforms

CLUSTER = np.array([[0.06, 0.00, 0.00],
                    [0.00, 0.05, 0.01],
                    [-0.05, -0.01, 0.00],
                    [0.01, -0.04, 0.03]])


def best_of(fn, repeats=3):
    """Best wall-clock time of `repeats` runs; the CPU time of that run is kept in CPU."""
    best, out = np.inf, None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if wall < best:
            best, CPU[0] = wall, cpu
    return best, out


CPU = [0.0]      # process CPU time of the last best_of's best run (robust to a busy machine)


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def loop_joint_angles(T_lab_prox, T_lab_dist):
    out = np.empty((len(T_lab_prox), 3))
    for n in range(len(T_lab_prox)):
        T = np.linalg.inv(T_lab_prox[n]) @ T_lab_dist[n]
        out[n] = Rotation.from_matrix(T[:3, :3]).as_euler("ZXY")
    return out


def loop_fit_pose(reference, observed):
    out = np.full((len(observed), 4, 4), np.nan)
    for n in range(len(observed)):
        seen = ~np.isnan(observed[n]).any(axis=1)
        if seen.sum() < 3:
            continue
        r, o = reference[seen], observed[n, seen]
        rc, oc = r.mean(axis=0), o.mean(axis=0)
        U, _, Vt = np.linalg.svd((o - oc).T @ (r - rc))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
        R = U @ D @ Vt
        out[n, :3, :3] = R
        out[n, :3, 3] = oc - R @ rc
        out[n, 3] = [0, 0, 0, 1]
    return out


def batched_svd_fit_pose(reference, observed):
    """The same fit with one batched np.linalg.svd over frames (complete data only)."""
    rc, oc = reference.mean(axis=0), observed.mean(axis=1)
    A = np.swapaxes(observed - oc[:, None], 1, 2) @ (reference - rc)
    U, _, Vt = np.linalg.svd(A)
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    R = U @ Vt
    out = np.zeros((len(observed), 4, 4))
    out[:, :3, :3] = R
    out[:, :3, 3] = oc - R @ rc
    out[:, 3, 3] = 1.0
    return out


def report(name, t_vec, t_loop, n, n_loop, diff, target):
    t_loop_scaled = t_loop * n / n_loop
    note = "" if n_loop == n else f" (loop timed on {n_loop} frames, scaled)"
    ok = "meets" if t_vec < target else "MISSES"
    print(f"{name:<34} vectorised {t_vec:6.3f} s (cpu {CPU[0]:5.3f} s)   "
          f"loop {t_loop_scaled:6.2f} s{note}   "
          f"ratio {t_loop_scaled / t_vec:7.1f}x   max |diff| {diff:.1e}   "
          f"({ok} target < {target} s)")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--loop-frames", type=int, default=None)
    args = parser.parse_args(argv)
    n = args.frames
    n_loop = min(args.loop_frames or n, n)
    rng = np.random.default_rng(0)
    print(f"markerlab kinematics benchmark: {n} frames; numpy {np.__version__}, "
          f"Python {platform.python_version()}, {os.cpu_count()} CPUs")

    # Joint angles.
    T_lab_prox = transforms.from_rotation_translation(
        Rotation.random(n, rng=rng).as_matrix(), rng.uniform(-1, 1, (n, 3)))
    a = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-0.5, 0.5, n),
                         rng.uniform(-0.8, 0.8, n)])
    T_prox_dist = transforms.from_rotation_translation(
        angles.rotation_matrix(a, sequence="ZXY", convention="body"), [0.0, -0.4, 0.0])
    T_lab_dist = T_lab_prox @ T_prox_dist
    t_vec, got = best_of(lambda: joints.joint_angles(
        T_lab_prox, T_lab_dist, sequence="ZXY", convention="body"))
    t_loop, ref = timed(lambda: loop_joint_angles(T_lab_prox[:n_loop], T_lab_dist[:n_loop]))
    report("joint_angles (body ZXY)", t_vec, t_loop, n, n_loop,
           np.abs(got[:n_loop] - ref).max(), 0.2)

    # fit_pose, 4-marker cluster, 0.5 mm noise.
    R = Rotation.random(n, rng=rng).as_matrix()
    obs = np.einsum("nij,mj->nmi", R, CLUSTER) + rng.uniform(-2, 2, (n, 1, 3))
    obs += rng.normal(scale=0.5e-3, size=obs.shape)
    t_vec, got = best_of(lambda: frames.fit_pose(CLUSTER, obs))
    t_loop, ref = timed(lambda: loop_fit_pose(CLUSTER, obs[:n_loop]))
    report("fit_pose (4 markers)", t_vec, t_loop, n, n_loop,
           np.abs(got[:n_loop] - ref).max(), 0.5)
    t_svd, ref_svd = best_of(lambda: batched_svd_fit_pose(CLUSTER, obs))
    print(f"{'  (batched np.linalg.svd, same fit)':<34} {t_svd:6.3f} s (cpu {CPU[0]:5.3f} s)   "
          f"fit_pose is {t_svd / t_vec:.1f}x faster   max |diff| "
          f"{np.abs(got - ref_svd).max():.1e}")

    gappy = obs.copy()
    gappy[rng.random(gappy.shape[:2]) < 0.1] = np.nan
    t_vec, got = best_of(lambda: frames.fit_pose(CLUSTER, gappy))
    t_loop, ref = timed(lambda: loop_fit_pose(CLUSTER, gappy[:n_loop]))
    seen3 = (~np.isnan(gappy[:n_loop, :, 0])).sum(axis=1) >= 3
    report("fit_pose (4 markers, 10 % missing)", t_vec, t_loop, n, n_loop,
           np.abs(got[:n_loop][seen3] - ref[seen3]).max(), 0.5)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
