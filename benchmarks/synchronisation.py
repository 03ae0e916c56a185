"""Time offsets of unsynchronised cameras: recovered against the truth, and what correcting
them does to the calibration and to triangulated markers.

1. ``board``: the renderer's 4-camera rig (synthetic_images.rig.default_rig, 1280 x 720) and
   its hand-held board motion (synthetic_images.scene.board_motion, 30 s), filmed at 50 fps
   in 60 bursts of 4 frames (one every half second); camera c's frame k shows the board at
   ``times[k] + offset_c`` with offsets drawn uniformly in -15..+15 ms, corners projected
   exactly with Gaussian noise. calibration.synchronisation.estimate_time_offsets from
   intrinsics 1 % / 2-3 px / 20 % off (a camera's own calibration), then
   calibration.bundle.bundle_adjust on the synchronised footage (the same motion and noise,
   offsets 0), as recorded and resampled with the estimated offsets; camera centres and
   orientations relative to camera 0 against the truth.
2. ``markers``: the renderer's walking subject (22 landmarks, 100 frames at 50 fps) through
   the same rig, the same offsets: capture.synchronisation.estimate_offsets_from_markers with
   the true rig, and triangulation (capture.triangulate) of the synchronised, recorded and
   corrected tracks against the true paths.
3. ``caliscope``: caliscope's real 4-webcam recording (57 frames, about 6 fps; cam_1 known
   to be out of step): the offsets, their stability (each half of the recording alone), and
   the triangulated board's corner spacing (printed 54.0 mm) before and after correcting.

   ``noisy``: as ``board``, one camera with 1 px of noise (a blurred or badly focused one).

Run:  .venv/bin/python benchmarks/synchronisation.py [board|noisy|markers|caliscope] [SEEDS]
"""

from __future__ import annotations

import csv
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from calibration.bundle import bundle_adjust  # noqa: E402
from calibration.interpolation import resample_observations  # noqa: E402
from calibration.rig import CameraRig  # noqa: E402
from calibration.synchronisation import estimate_time_offsets  # noqa: E402
from capture.synchronisation import estimate_offsets_from_markers  # noqa: E402
from capture.triangulation import triangulate  # noqa: E402
from tests.calibration._desynchronised import perturbed  # noqa: E402

RATE = 50.0


def renderer_rig():
    from synthetic_images.rig import default_rig

    return default_rig(4, (1280, 720), seed=0)


def offsets_for(seed, n_cams=4):
    rng = np.random.default_rng([seed, 99])
    return np.r_[0.0, rng.uniform(-0.015, 0.015, n_cams - 1)]


def board_footage(cams, offsets, rng, noise):
    """Board corners (n_cams, 240, 35, 2) px in bursts, and their nominal times (240,) s;
    `noise` per coordinate, px: one value, or one per camera."""
    from synthetic_images.layout import CALIBRATION_BOARD
    from synthetic_images.scene import board_motion

    obj = CALIBRATION_BOARD.corners_local()
    times = (np.arange(60)[:, None] * 0.5 + np.arange(4)[None] / RATE).ravel()
    img = np.full((len(cams), times.size, len(obj), 2), np.nan)
    for c, cam in enumerate(cams):
        T = board_motion(times + offsets[c], cams, duration=30.0)
        X = np.einsum("fij,pj->fpi", T[:, :3, :3], obj) + T[:, None, :3, 3]
        v = cam.center - X.mean(axis=1)
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
        faces = np.einsum("fi,fi->f", v, -T[:, :3, 2]) > np.cos(np.deg2rad(75))
        px = cam.project(X) + rng.normal(0, np.broadcast_to(noise, (len(cams),))[c],
                                         X.shape[:-1] + (2,))
        px[~cam.in_image(px)] = np.nan
        px[~faces] = np.nan
        img[c] = px
    return img, times, obj


def camera_errors(cams, truth):
    """Centre (mm) and orientation (deg) errors of cameras 1.. relative to camera 0."""
    T0 = truth[0].T_cam_lab
    centre, angle = [], []
    for est, true in zip(cams[1:], truth[1:]):
        T = np.asarray(est.T_cam_lab) @ T0
        centre.append(1e3 * np.linalg.norm(-T[:3, :3].T @ T[:3, 3] - true.center))
        angle.append(np.rad2deg(Rotation.from_matrix(T[:3, :3] @ true.rotation_matrix.T).magnitude()))
    return np.array(centre), np.array(angle)


def board(seeds=3, noise=0.05):
    cams = renderer_rig()
    init = [perturbed(c) for c in cams]
    print(f"\nboard: renderer rig and board motion, 60 bursts x 4 frames at {RATE:g} fps, "
          f"{noise} px noise, intrinsics 1 % / 2-3 px / 20 % off")
    _board_rows(cams, init, range(seeds), noise)


def noisy(seeds=1, noise=0.05, noisy_px=1.0):
    """As `board`, cam_02 with `noisy_px` of noise (a blurred or badly focused camera)."""
    cams = renderer_rig()
    init = [perturbed(c) for c in cams]
    print(f"\nboard, one noisy camera: as above, cam_02 at {noisy_px} px noise, the others at {noise}")
    r = _board_rows(cams, init, range(seeds), np.array([noise, noise, noisy_px, noise]))
    print(r.summary())


def _board_rows(cams, init, seeds, noise):
    r = None
    print("| seed | true offsets ms | error ms (cam 1..3) | stderr ms | estimate s (CPU) | "
          "centre mm sync / recorded / corrected | rotation deg sync / recorded / corrected |")
    print("|---|---|---|---|---|---|---|")
    totals = []
    for seed in seeds:
        off = offsets_for(seed)
        img, times, obj = board_footage(cams, off, np.random.default_rng(seed), noise)
        sync, _, _ = board_footage(cams, np.zeros(4), np.random.default_rng(seed), noise)
        c0 = time.process_time()
        r = estimate_time_offsets(img, init, obj, times=times)
        cpu = time.process_time() - c0
        rows = []
        for im in (sync, img, resample_observations(img, None, r, times=times)):
            rows.append(camera_errors(bundle_adjust(init, im, obj).cameras, cams))
        err = 1e3 * (r.offsets_s - off)
        totals.append([np.abs(err[1:]).max()] + [x.mean() for pair in rows for x in pair])
        print(f"| {seed} | {' '.join(f'{1e3 * o:+.2f}' for o in off[1:])} | "
              f"{' '.join(f'{e:+.3f}' for e in err[1:])} | "
              f"{' '.join(f'{1e3 * s:.3f}' for s in r.stderr_s[1:])} | {cpu:.1f} | "
              f"{' / '.join(f'{c.mean():.2f}' for c, _ in rows)} | "
              f"{' / '.join(f'{a.mean():.3f}' for _, a in rows)} |")
    t = np.array(totals)
    print(f"worst offset error {t[:, 0].max():.3f} ms; mean centre error sync {t[:, 1].mean():.2f}, "
          f"recorded {t[:, 3].mean():.2f}, corrected {t[:, 5].mean():.2f} mm (corrected / sync "
          f"{t[:, 5].mean() / t[:, 1].mean():.2f}); rotation {t[:, 2].mean():.3f} / "
          f"{t[:, 4].mean():.3f} / {t[:, 6].mean():.3f} deg")
    return r


def walking_tracks(cams, offsets, rng, noise, n_frames=100):
    """Landmark pixels (n_cams, n_frames, 22, 2) of the renderer's walking subject, camera c
    at times + offsets[c], and the true paths (n_frames, 22, 3) at the common instants."""
    from synthetic_images.scene import landmark_positions
    from synthetic_images.session import SessionSpec

    subject = SessionSpec(frames=n_frames).subject()
    times = np.arange(n_frames) / RATE

    def paths(t):
        return np.stack(list(landmark_positions(subject, subject.state(t)).values()), axis=1)

    obs = np.full((len(cams), n_frames, paths(times[:1]).shape[1], 2), np.nan)
    for c, cam in enumerate(cams):
        px = cam.project(paths(times + offsets[c]))
        px = px + rng.normal(0, noise, px.shape)
        px[~cam.in_image(px)] = np.nan
        obs[c] = px
    return obs, paths(times)


def markers(seeds=3, noise=0.1):
    cams = renderer_rig()
    rig = CameraRig(cams)
    print(f"\nmarkers: renderer rig, walking subject (22 landmarks, 100 frames at {RATE:g} fps), "
          f"{noise} px noise, true rig")
    print("| seed | true offsets ms | error ms (cam 1..3) | stderr ms | estimate s (CPU) | "
          "triangulation RMS mm sync / recorded / corrected | corrected / sync |")
    print("|---|---|---|---|---|---|---|")
    for seed in range(seeds):
        off = offsets_for(seed)
        obs, truth = walking_tracks(cams, off, np.random.default_rng(seed), noise)
        sync, _ = walking_tracks(cams, np.zeros(4), np.random.default_rng(seed), noise)
        c0 = time.process_time()
        r = estimate_offsets_from_markers(rig, obs, RATE)
        cpu = time.process_time() - c0
        rms = []
        for o in (sync, obs, resample_observations(obs, RATE, r)):
            d = np.linalg.norm(triangulate(rig, o).points - truth, axis=-1)
            rms.append(1e3 * np.sqrt(np.nanmean(d ** 2)))
        err = 1e3 * (r.offsets_s - off)
        print(f"| {seed} | {' '.join(f'{1e3 * o:+.2f}' for o in off[1:])} | "
              f"{' '.join(f'{e:+.4f}' for e in err[1:])} | "
              f"{' '.join(f'{1e3 * s:.4f}' for s in r.stderr_s[1:])} | {cpu:.1f} | "
              f"{' / '.join(f'{x:.3f}' for x in rms)} | {rms[2] / rms[0]:.3f} |")


def caliscope_footage():
    """caliscope's board detections (4, 57, 12, 2), camera_array.toml, the board, and the
    nominal frame times (the median of the cameras' recorded timestamps), or None."""
    from benchmarks.calibration import caliscope_views

    data = caliscope_views()
    if data is None:
        return None
    board_, initial, img = data
    stamps = (ROOT.parent / "shared" / "data" / "caliscope_multicam" / "post_optimization"
              / "calibration" / "extrinsic" / "timestamps.csv")
    with open(stamps) as fh:
        rows = list(csv.DictReader(fh))
    first = min(int(row["sync_index"]) for row in rows)
    t = np.full(img.shape[:2], np.nan)
    for row in rows:
        t[int(row["cam_id"]), int(row["sync_index"]) - first] = float(row["frame_time"])
    times = np.nanmedian(t, axis=0)
    return board_, initial, img, times - times[0], 1e3 * np.nanstd(t - times, axis=1)


def caliscope():
    from benchmarks.calibration import spacing_mm

    data = caliscope_footage()
    if data is None:
        print("caliscope data not found; skipped")
        return
    board_, initial, img, times, stamp_ms = data
    print(f"\ncaliscope post_optimization: 57 frames, {1e3 * np.median(np.diff(times)):.1f} ms "
          "apart; intrinsics of camera_array.toml; recorded timestamps' std about the median "
          + ", ".join(f"{n} {s:.1f} ms" for n, s in zip(initial.names, stamp_ms)))
    c0 = time.process_time()
    r = estimate_time_offsets(img, list(initial), board_, times=times)
    print(r.summary())
    print(f"(estimate: {time.process_time() - c0:.1f} s CPU)")
    print("| part | " + " | ".join(f"{n} ms" for n in initial.names[1:]) + " |")
    print("|---|" + "---|" * (len(initial) - 1))
    for name, sl in (("all 57 frames", slice(None)), ("frames 0-28", slice(0, 29)),
                     ("frames 28-56", slice(28, 57))):
        part = r if name.startswith("all") else estimate_time_offsets(
            img[:, sl], list(initial), board_, times=times[sl])
        print(f"| {name} | " + " | ".join(
            f"{1e3 * o:+.1f} +/- {1e3 * s:.1f}" for o, s in zip(part.offsets_s[1:], part.stderr_s[1:]))
            + " |")
    corrected = resample_observations(img, None, r, times=times)
    print("| footage | mean mm | std mm | max-min mm | p5-p95 mm | frames (2+ cams) | "
          "RMS px cam_0..3 | views cam_0..3 | desynchronised views left out |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, im in (("as recorded", img), ("offsets corrected", corrected)):
        b = bundle_adjust(list(initial), im, board_.object_points)
        use = np.isfinite(b.view_rms_px)
        m, sd, st, p = spacing_mm(b.cameras, np.where(use[..., None, None], im, np.nan))
        print(f"| {name} | {m:.3f} | {sd:.3f} | {st:.3f} | {p:.3f} | {int((use.sum(axis=0) >= 2).sum())} "
              f"| {' '.join(f'{x:.2f}' for x in b.rms_px)} | {' '.join(str(int(n)) for n in b.views_used)} "
              f"| {len(b.desynchronised)} |")


if __name__ == "__main__":
    import cv2

    print(f"OpenCV {cv2.__version__}, numpy {np.__version__}")
    parts = sys.argv[1:2] or ["board", "noisy", "markers", "caliscope"]
    seeds = [int(a) for a in sys.argv[2:3]]
    for part in parts:
        {"board": board, "noisy": noisy, "markers": markers, "caliscope": caliscope}[part](*seeds)
