"""Reconstruction and labelling of identical markers: time per frame against a naive matcher.

Run from the project root:

    python -m benchmarks.labelling [--frames 100] [--naive-frames 4] [--repeat 3]

The process pins itself to one CPU and limits BLAS threads to one, so every method runs on one
core; times are process CPU time (best of ``--repeat`` runs), which other jobs sharing the
machine disturb less than wall-clock time.

Scene (tests/capture/spheres_scene.py): the synthetic walking subject of the default session
(50 Hz) wearing 40 identical spheres (the lower-limb marker set with 4-sphere cluster plates,
medial malleoli off), seen by the default rig of 4 and of 8 cameras (1280x720) with 0.3 px
noise, body occlusion and 3 % dropouts. The subject's static trial is labelled first (not
timed). Timed per frame of the walking trial:

- ours: :func:`capture.correspondence.reconstruct_frames` (epipolar candidates, support,
  triangulation, one-use assignment), then :func:`capture.tracking3d.link_tracks` and
  :func:`capture.labelling.label_trial`;
- naive: the textbook all-pairs matcher in plain Python, frame by frame: every pair of blobs of
  every camera pair tested against the epipolar line, each match triangulated by an SVD DLT,
  every other camera's blobs scanned for support, candidates triangulated again and assigned
  greedily (more views, then smaller error) -- the same algorithm as ours, unvectorised; timed
  on ``--naive-frames`` frames.

Reported: milliseconds per frame, ghosts (points built from blobs of different markers, % of
the points), missed markers (seen by 2+ cameras but not reconstructed, %), and, for ours, the
share of the template markers' reconstructed samples that carry the right label (the plates'
fourth spheres are in no template: they are left unlabelled, ``*0``, ``*1``, ...) and the
samples carrying another marker's label.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

import argparse  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from capture.correspondence import reconstruct_frames  # noqa: E402
from capture.labelling import label_trial  # noqa: E402
from capture.labelling_static import label_static  # noqa: E402
from capture.tracking3d import link_tracks  # noqa: E402
from kinematics.model import load_model  # noqa: E402
from tests.capture import spheres_scene as S  # noqa: E402

SUBJECT = dict(height=1.75, placement_sd=0.01, plate_turn_deg=10.0, seed=0)


def naive_reconstruct(rig, tables, frames, *, epipolar_px=2.0, support_px=2.5, max_error_px=1.5):
    """The all-pairs matcher, frame by frame in Python. Returns (frame, views (C,)) per point."""
    cams = list(rig)
    P = [cam.T_cam_lab[:3] for cam in cams]
    out = []
    for f in frames:
        rows = [np.flatnonzero(t.frame == f) for t in tables]
        px = [t.centres[r] for t, r in zip(tables, rows)]
        xy = [cam.undistort(p) for cam, p in zip(cams, px)]
        cands = []
        for i in range(len(cams)):
            for j in range(i + 1, len(cams)):
                R = cams[j].rotation_matrix @ cams[i].rotation_matrix.T
                t = cams[j].translation - R @ cams[i].translation
                E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
                fi, fj = cams[i].matrix[0, 0], cams[j].matrix[0, 0]
                for a in range(len(px[i])):
                    xa = np.r_[xy[i][a], 1.0]
                    la = E @ xa
                    for b in range(len(px[j])):
                        xb = np.r_[xy[j][b], 1.0]
                        alg = abs(xb @ la)
                        lb = E.T @ xb
                        if alg / np.hypot(*la[:2]) * fj > epipolar_px or alg / np.hypot(*lb[:2]) * fi > epipolar_px:
                            continue
                        views = {i: a, j: b}
                        X = _dlt([P[i], P[j]], [xy[i][a], xy[j][b]])
                        for k in range(len(cams)):
                            if k in views or not len(px[k]):
                                continue
                            d = np.linalg.norm(px[k] - cams[k].project(X), axis=1)
                            if d.min() <= support_px:
                                views[k] = int(np.argmin(d))
                        cands.append(views)
        scored = []
        for views in {tuple(sorted(v.items())) for v in cands}:
            ks = [k for k, _ in views]
            X = _dlt([P[k] for k in ks], [xy[k][b] for k, b in views])
            err = np.sqrt(np.mean([np.sum((cams[k].project(X) - px[k][b]) ** 2) for k, b in views]))
            if err <= max_error_px:
                scored.append((-len(views), err, views))
        used = set()
        for _, _, views in sorted(scored, key=lambda s: (s[0], s[1])):
            if any((k, b) in used for k, b in views):
                continue
            used.update(views)
            v = np.full(len(cams), -1)
            for k, b in views:
                v[k] = rows[k][b]
            out.append((f, v))
    return out


def _dlt(Ps, xs):
    A = np.concatenate([[x[0] * P[2] - P[0], x[1] * P[2] - P[1]] for P, x in zip(Ps, xs)])
    X = np.linalg.svd(A)[2][-1]
    return X[:3] / X[3]


def _truth_of_views(views, ids):
    marks = [ids[c][v] for c, v in enumerate(views) if v >= 0]
    return marks[0] if len(set(marks)) == 1 and marks[0] >= 0 else -1


def _labels_right(traj, scene, pts, ids):
    """Share of the template markers' reconstructed samples (frame, marker) whose label's column
    holds them (within 10 mm) in that frame, and the samples carrying another marker's label."""
    truth = S.point_truth(pts, ids, scene)
    present = np.zeros((scene.n_frames, len(scene.labels)), bool)
    present[pts.frame[truth >= 0], truth[truth >= 0]] = True
    ours = [k for k in traj.labels if k in scene.labels]
    present = present[:, [scene.labels.index(k) for k in ours]]
    right = np.zeros_like(present)
    wrong = 0
    for j, lab in enumerate(ours):
        d = np.linalg.norm(traj.positions[:, traj.labels.index(lab), None] - scene.positions, axis=-1)
        own = scene.labels.index(lab)
        right[:, j] = d[:, own] < 0.01
        wrong += int(np.sum((d.min(axis=1) < 0.01) & (d.argmin(axis=1) != own)))
    return (right & present).sum() / max(int(present.sum()), 1), wrong


def run_rig(n_cams: int, args):
    model = load_model()
    rig = S.rig(n_cams)
    static = S.sphere_scene(static=True, frames=10, four_sphere_plates=True, **SUBJECT)
    tables, _ = S.observe(rig, static, seed=1)
    labeller = label_static(model, link_tracks(reconstruct_frames(rig, tables)))
    walk = S.sphere_scene(frames=args.frames, four_sphere_plates=True, remove=("LMMA", "RMMA"), **SUBJECT)
    tables, ids = S.observe(rig, walk, seed=2)
    worn = [k for k in labeller.labels if k in walk.labels]
    best = [np.inf, np.inf]
    for _ in range(args.repeat):
        t0 = time.process_time()
        pts = reconstruct_frames(rig, tables)
        t1 = time.process_time()
        traj, report = label_trial(labeller, link_tracks(pts), rate=walk.rate, labels=worn)
        t2 = time.process_time()
        best = [min(best[0], t1 - t0), min(best[1], t2 - t1)]
    truth = S.point_truth(pts, ids, walk)
    can = S.reconstructable(tables, ids, walk.n_frames, len(walk.labels))
    got = np.zeros_like(can)
    got[pts.frame[truth >= 0], truth[truth >= 0]] = True
    right, wrong = _labels_right(traj, walk, pts, ids)
    F = walk.n_frames
    rows = [(n_cams, "ours", 1000 * best[0] / F, 1000 * best[1] / F, 1000 * sum(best) / F,
             100 * (truth < 0).mean(), 100 * (can & ~got).sum() / can.sum(), f"{100 * right:.2f}", str(wrong))]
    frames = np.linspace(0, F - 1, args.naive_frames).astype(int)
    t0 = time.process_time()
    naive = naive_reconstruct(rig, tables, frames)
    dt = (time.process_time() - t0) / len(frames)
    n_truth = np.array([_truth_of_views(v, ids) for _, v in naive])
    can_f = can[frames]
    got_f = np.zeros_like(can_f)
    pos = {f: i for i, f in enumerate(frames)}
    for (f, _), m in zip(naive, n_truth):
        if m >= 0:
            got_f[pos[f], m] = True
    rows.append((n_cams, f"naive all-pairs ({len(frames)} frames)", 1000 * dt, float("nan"), 1000 * dt,
                 100 * (n_truth < 0).mean(), 100 * (can_f & ~got_f).sum() / can_f.sum(), "", ""))
    return rows, report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--naive-frames", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args(argv)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    with threadpool_limits(1):
        # compile the kernels once (numba caches them) before anything is timed
        run_rig(4, argparse.Namespace(frames=10, naive_frames=1, repeat=1))
        print(f"# labelling benchmark: 40 identical markers, {args.frames} frames at 50 Hz, one core "
              f"(cpu {sorted(os.sched_getaffinity(0))}), commit {commit}, numpy {np.__version__}, "
              f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cpus")
        print("| cameras | method | reconstruction ms/frame | tracking + labelling ms/frame | total ms/frame "
              "| ghosts % | missed % | right labels % | wrong labels |")
        print("|---|---|---|---|---|---|---|---|---|")
        speed = {}
        for n_cams in (4, 8):
            rows, report = run_rig(n_cams, args)
            for r in rows:
                cells = [f"{v:.2f}" if isinstance(v, float) and np.isfinite(v) else ("" if isinstance(v, float)
                         else str(v)) for v in r]
                print("| " + " | ".join(cells) + " |")
            speed[n_cams] = rows[1][4] / rows[0][2]
        print(f"\nnaive / ours (reconstruction): {speed[4]:.0f}x with 4 cameras, {speed[8]:.0f}x with 8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
