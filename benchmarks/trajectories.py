"""Speed of marker-trajectory files, gap filling and filtering, each against a baseline run here.

    python -m benchmarks.trajectories [--frames 6000] [--markers 40]

One synthetic trial (`--frames` x `--markers`, 100 Hz, smooth paths, 5 % of the samples
missing in gaps of 1-8 frames) is timed through:

* files: ``to_trc``/``from_trc`` and ``to_csv``/``from_csv`` against ``np.savetxt`` /
  ``np.loadtxt`` of the same numeric table (no headers, no missing-value handling);
  ``to_c3d``/``from_c3d`` against bare ``ezc3d`` writing and reading the same points;
* ``fill_gaps`` against a loop over gaps fitting one local ``CubicSpline`` per gap;
* ``lowpass`` against a loop over markers, runs and coordinates calling ``sosfiltfilt``;
* ``rigid_body_fill`` of a 4-marker cluster against a per-frame loop of ``fit_pose``.

Times are the best of 3 runs (wall clock). Ratios > 1 mean markerlab is faster.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import ezc3d
import numpy as np
from scipy.interpolate import CubicSpline
from scipy.signal import sosfiltfilt

from capture.filtering import butterworth_sos, lowpass, min_run_length
from capture.gapfill import fill_gaps, gap_runs, rigid_body_fill
from capture.trajectories import MarkerTrajectories
from kinematics.frames import fit_pose


def best(f, repeat=3):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = f()
        times.append(time.perf_counter() - t0)
    return min(times), out


def synthetic(n_frames, n_markers, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames) / 100.0
    freq = rng.uniform(0.5, 2.0, (n_markers, 3))
    phase = rng.uniform(0, 2 * np.pi, (n_markers, 3))
    p = 0.2 * np.sin(2 * np.pi * freq * t[:, None, None] + phase) + rng.uniform(-1, 1, (n_markers, 3))
    missing = np.zeros((n_frames, n_markers), bool)
    n_gaps = int(0.05 * n_frames * n_markers / 4.5)
    starts = rng.integers(1, n_frames - 10, n_gaps)
    lengths = rng.integers(1, 9, n_gaps)
    cols = rng.integers(0, n_markers, n_gaps)
    for s, ln, c in zip(starts, lengths, cols):
        missing[s:s + ln, c] = True
    p[missing] = np.nan
    return MarkerTrajectories([f"M{i:03d}" for i in range(n_markers)], 100.0, p)


def loop_fill(traj, max_gap=10):
    p = traj.positions.copy()
    for m, s, e in zip(*gap_runs(traj.missing)):
        if s == 0 or e == traj.n_frames or e - s > max_gap:
            continue
        lo, hi = max(0, s - 4), min(traj.n_frames, e + 4)
        x = np.arange(lo, hi)
        ok = ~np.isnan(p[lo:hi, m, 0])
        p[s:e, m] = CubicSpline(x[ok], p[lo:hi, m][ok], axis=0)(np.arange(s, e))
    return p


def loop_lowpass(traj):
    sos = butterworth_sos(6.0, traj.rate, 4)
    p = traj.positions.copy()
    shortest = min_run_length(4)
    for m, s, e in zip(*gap_runs(~traj.missing)):
        if e - s >= shortest:
            for k in range(3):
                p[s:e, m, k] = sosfiltfilt(sos, p[s:e, m, k])
    return p


def loop_rigid(cluster, reference):
    out = cluster.copy()
    for f in range(cluster.shape[0]):
        seen = ~np.isnan(cluster[f, :, 0])
        if seen.all() or seen.sum() < 3:
            continue
        T = fit_pose(reference, cluster[f])
        out[f, ~seen] = reference[~seen] @ T[:3, :3].T + T[:3, 3]
    return out


def row(name, ours, base, note=""):
    print(f"{name:<34} markerlab {ours:8.3f} s   baseline {base:8.3f} s   ratio {base / ours:6.2f}x  {note}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=6000)
    parser.add_argument("--markers", type=int, default=40)
    args = parser.parse_args(argv)
    traj = synthetic(args.frames, args.markers)
    n, m = traj.n_frames, traj.n_markers
    print(f"markerlab trajectories benchmark: {n} frames x {m} markers, "
          f"{traj.missing.mean():.1%} missing; numpy {np.__version__}, "
          f"Python {platform.python_version()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    table = np.column_stack([np.arange(1, n + 1), traj.times, traj.positions.reshape(n, -1) * 1e3])

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t_ours, _ = best(lambda: traj.to_trc(tmp / "a.trc"))
        t_base, _ = best(lambda: np.savetxt(tmp / "b.txt", table, fmt="%.5f", delimiter="\t"))
        row("TRC write", t_ours, t_base, "(savetxt of the bare table)")
        t_ours, back = best(lambda: MarkerTrajectories.from_trc(tmp / "a.trc"))
        t_base, _ = best(lambda: np.loadtxt(tmp / "b.txt", delimiter="\t"))
        ok = np.array_equal(np.isnan(back.positions), traj.missing[..., None].repeat(3, -1))
        row("TRC read", t_ours, t_base, f"(loadtxt of the bare table; NaN pattern kept: {ok})")
        t_ours, _ = best(lambda: traj.to_csv(tmp / "a.csv"))
        t_base, _ = best(lambda: np.savetxt(tmp / "b.csv", table, fmt="%.17g", delimiter=","))
        row("CSV write", t_ours, t_base)
        t_ours, back = best(lambda: MarkerTrajectories.from_csv(tmp / "a.csv"))
        t_base, _ = best(lambda: np.loadtxt(tmp / "b.csv", delimiter=","))
        exact = np.array_equal(back.positions, traj.positions, equal_nan=True)
        row("CSV read", t_ours, t_base, f"(exact round trip: {exact})")

        def bare_write():
            c = ezc3d.c3d()
            c["parameters"]["POINT"]["RATE"]["value"] = [100.0]
            c["parameters"]["POINT"]["LABELS"]["value"] = list(traj.labels)
            pts = np.ones((4, m, n))
            pts[:3] = np.transpose(np.nan_to_num(traj.positions) * 1e3, (2, 1, 0))
            c["data"]["points"] = pts
            c.write(str(tmp / "b.c3d"))

        t_ours, _ = best(lambda: traj.to_c3d(tmp / "a.c3d"))
        t_base, _ = best(bare_write)
        row("C3D write", t_ours, t_base, "(bare ezc3d, no residual word, not atomic)")
        t_ours, back = best(lambda: MarkerTrajectories.from_c3d(tmp / "a.c3d"))
        t_base, _ = best(lambda: ezc3d.c3d(str(tmp / "b.c3d"))["data"]["points"])
        row("C3D read", t_ours, t_base, "(bare ezc3d read)")

    t_ours, filled = best(lambda: fill_gaps(traj, max_gap=10))
    t_base, looped = best(lambda: loop_fill(traj))
    diff = np.nanmax(np.abs(filled.positions - looped)) * 1e3
    row("fill_gaps (max_gap 10)", t_ours, t_base, f"(loop of local splines; max |diff| {diff:.3f} mm)")
    t_ours, smooth = best(lambda: lowpass(traj))
    t_base, looped = best(lambda: loop_lowpass(traj))
    diff = np.nanmax(np.abs(smooth.positions - looped))
    row("lowpass 6 Hz order 4", t_ours, t_base, f"(loop over runs and axes; max |diff| {diff:.1e} m)")

    rng = np.random.default_rng(1)
    reference = rng.uniform(-0.06, 0.06, (4, 3))
    t = np.arange(n) / 100.0
    angle = 0.8 * np.sin(2 * np.pi * 0.5 * t)
    R = np.zeros((n, 3, 3))
    R[:, 0, 0] = R[:, 1, 1] = np.cos(angle)
    R[:, 0, 1], R[:, 1, 0] = -np.sin(angle), np.sin(angle)
    R[:, 2, 2] = 1.0
    cluster = np.einsum("fij,mj->fmi", R, reference) + np.stack([t, 0 * t, 1 + 0 * t], -1)[:, None]
    cluster[rng.random((n, 4)) < 0.1] = np.nan
    ctraj = MarkerTrajectories(["C1", "C2", "C3", "C4"], 100.0, cluster)
    t_ours, out = best(lambda: rigid_body_fill(ctraj, ctraj.labels, reference=reference))
    t_base, looped = best(lambda: loop_rigid(cluster, reference))
    diff = np.nanmax(np.abs(out.positions - looped))
    row("rigid_body_fill (4 markers)", t_ours, t_base, f"(per-frame fit_pose loop; max |diff| {diff:.1e} m)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
