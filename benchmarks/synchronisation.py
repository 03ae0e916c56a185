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
4. ``session``: a session rendered by the project's renderer (synthetic_images.make_session:
   the demo's 4 cameras at 1280 x 720 and 50 fps, 100 walking frames; calibration footage in 60
   bursts of 6 consecutive frames), its cameras cam_01..cam_03 exposing +8, -12 and +15 ms off
   cam_00, through the whole pipeline (capture.app.pipeline.run_session); against the truth:
   the offsets recovered (from the board, and from the walking trial's markers), camera-centre
   errors, walking-marker RMS and joint angles, for the same session rendered in step
   ("sync"), the desynchronised one processed as synchronised (session.toml's time offsets
   given as 0: "uncorrected") and processed as it comes ("corrected").
5. ``field``: the field session an outside reviewer measured: 5 cameras at 60 fps, offsets
   +8, -12, +5, -15 ms (cam_01..cam_04), cam_02 with 8 grey levels of sensor noise and 1.2 px
   of defocus, 4 ms motion blur, every image JPEG-compressed at quality 85; the board waved
   through the footage (bursts of 6 frames), the subject walking. The run must complete, name
   the desynchronised and the noisy cameras, and give cameras within 3 mm, walking markers
   under 0.8 mm RMS, flexion under 0.5 deg and every other angle under 1 deg.

Run:  .venv/bin/python -m benchmarks.synchronisation [board|noisy|markers|caliscope|session|field]
      [SEEDS] (sessions are rendered into $MARKERLAB_BENCH or /tmp/markerlab-sync-bench, and
      reused when they are there)
"""

from __future__ import annotations

import csv
import json
import os
import shutil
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
from calibration.simulation import unposed_guess as perturbed  # noqa: E402
from calibration.synchronisation import estimate_time_offsets  # noqa: E402
from capture.synchronisation import estimate_offsets_from_markers  # noqa: E402
from capture.triangulation import triangulate  # noqa: E402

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
    # the same through the pipeline's hook: calibrate_rig detects, estimates and resamples
    from calibration.rig_calibration import calibrate_rig

    videos = {n: ROOT.parent / "shared" / "data" / "caliscope_multicam" / "post_optimization"
              / "calibration" / "extrinsic" / f"{n}.mp4" for n in initial.names}
    rig, rep = calibrate_rig(videos, board_, initial, time_offsets="estimate", times=times)
    im = np.where(rep.views_used[..., None, None], rep.image_points, np.nan)
    m, sd, st, p = spacing_mm(list(rig), im)
    print(f"| calibrate_rig(time_offsets=\"estimate\") | {m:.3f} | {sd:.3f} | {st:.3f} | {p:.3f} | "
          f"{int((rep.views_used.sum(axis=0) >= 2).sum())} | "
          f"{' '.join(f'{rep.per_camera_rms_px[n]:.2f}' for n in rig.names)} | "
          f"{' '.join(str(rep.views_per_camera[n]) for n in rig.names)} | {len(rep.desynchronised)} |")
    print("\n".join(f"- {w}" for w in rep.warnings))


# ---------------------------------------------------------------------------- rendered sessions
BENCH = Path(os.environ.get("MARKERLAB_BENCH", "/tmp/markerlab-sync-bench"))
#: The rendered desynchronised session (make_session options) and its cameras' offsets.
SESSION = dict(cameras=4, size=(1280, 720), frames=100, static_frames=5, calibration_frames=360,
               calibration_burst=6, seed=0)
SESSION_OFFSETS = {"cam_01": 0.008, "cam_02": -0.012, "cam_03": 0.015}
#: The field session of the outside review.
FIELD = dict(cameras=5, size=(1280, 720), rate=60.0, frames=100, static_frames=5,
             calibration_frames=360, calibration_burst=6, seed=0, exposure=0.004, motion_blur=5,
             jpeg_quality=85, noise={"cam_02": 8.0}, blur={"cam_02": 1.2})
FIELD_OFFSETS = {"cam_01": 0.008, "cam_02": -0.012, "cam_03": 0.005, "cam_04": -0.015}


def rendered(name, **options):
    """A session rendered into BENCH/name (reused when its options match), its folder."""
    from synthetic_images.session import make_session

    folder = BENCH / name
    stamp = folder / "bench.json"
    wanted = json.loads(json.dumps(options, default=list))
    if not (stamp.is_file() and json.loads(stamp.read_text()) == wanted):
        t0 = time.perf_counter()
        make_session(folder / "session", overwrite=True, processes=2, **options)
        stamp.write_text(json.dumps(wanted))
        print(f"rendered {name} in {time.perf_counter() - t0:.0f} s")
    return folder / "session"


def processed(folder, name, *, offsets=None):
    """A fresh copy of the session `folder` at BENCH/name, with known `offsets` written into
    its session.toml ([cameras] time_offsets) when given, run through the whole pipeline;
    the session, the comparison with its truth, the seconds, and the error (or None)."""
    from capture.app.demo import compare_with_truth
    from capture.app.pipeline import run_session
    from capture.app.session import load_session
    from kinematics.validation import MarkerlabError

    dest = BENCH / name
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(folder, dest, ignore=shutil.ignore_patterns("output"))
    if offsets is not None:
        toml = dest / "session.toml"
        table = "[cameras.time_offsets]\n" + "".join(f"{k} = {v}\n" for k, v in offsets.items())
        toml.write_text(toml.read_text().replace("[cameras.calibration]", table + "\n[cameras.calibration]", 1))
    session = load_session(dest)
    t0 = time.perf_counter()
    error = None
    try:
        run_session(session, progress=False)
    except MarkerlabError as exc:
        error = str(exc)
    return session, compare_with_truth(session), time.perf_counter() - t0, error


def _calibration_rms(session):
    """The calibration's reprojection RMS, px (calibration.json), NaN without one."""
    path = session.output / "calibration.json"
    return json.loads(path.read_text()).get("rms_px", float("nan")) if path.is_file() else float("nan")


def _row(label, session, cmp, seconds, error):
    cal = cmp.get("calibration", {})
    centre = [v["position_mm"] for v in cal.values()]
    joints = cmp.get("joints", {})
    flex = [a.get("flexion", a.get("dorsiflexion")) for a in joints.values()]
    other = [v for a in joints.values() for k, v in a.items() if k not in ("flexion", "dorsiflexion")]
    flex = [v for v in flex if v is not None]
    other = [v for v in other if v is not None]
    rms = cmp.get("markers", {}).get("rms_mm")
    return (f"| {label} | {' '.join(f'{c:.2f}' for c in centre) or '-'} | "
            f"{max(centre) if centre else float('nan'):.2f} | {_calibration_rms(session):.4f} | "
            f"{rms if rms is not None else float('nan'):.3f} | "
            f"{max(flex) if flex else float('nan'):.3f} | {max(other) if other else float('nan'):.3f} | "
            f"{seconds:.0f} | {error or 'ok'} |")


def _offsets_rows(session, truth):
    """The board's offsets (calibration.json) and the walking trial's (its markers, with the
    calibrated rig) against the true ones, ms."""
    from calibration.rig import CameraRig
    from capture.trial_detection import detect_trial

    cal = json.loads((session.output / "calibration.json").read_text())
    t = cal["time_offsets"]
    true = np.array([1e3 * truth.get(n, 0.0) for n in t["cameras"]])
    det = detect_trial(session.trial_sources("walking"), session.worn(session.marker_set, "walking"),
                       session.dictionary, out=session.output / "walking", progress=False)
    rig = CameraRig.load(session.output / "calibration.toml")
    centres = np.array([lab[-3:-1] != "_c" for lab in det.labels])
    c0 = time.process_time()
    m = estimate_offsets_from_markers(rig, det.observations[:, :, centres], session.rate)
    cpu = time.process_time() - c0
    print("| estimate | " + " | ".join(f"{n} ms" for n in t["cameras"][1:]) + " | worst error ms |")
    print("|---|" + "---|" * len(t["cameras"]))
    print("| true | " + " | ".join(f"{x:+.2f}" for x in true[1:]) + " | |")
    for name, off, se in (("board (calibration)", t["offsets_s"], t["stderr_s"]),
                          (f"walking markers ({cpu:.1f} s CPU)", m.offsets_s, m.stderr_s)):
        off = 1e3 * np.array(off, float)
        se = 1e3 * np.array(se, float)
        print(f"| {name} | " + " | ".join(f"{o:+.2f} +/- {e:.2f}" for o, e in zip(off[1:], se[1:]))
              + f" | {np.nanmax(np.abs(off - true)[1:]):.3f} |")
    return cal


def _warnings(session, cal):
    print("\ncalibration warnings:")
    for w in cal["warnings"]:
        print(f"- {w}")
    for trial in session.trials:
        summary = json.loads((session.output / trial / "summary.json").read_text())["markers"]
        for w in (summary.get("time_offsets") or {}).get("warnings", []):
            print(f"- {trial}: {w}")


HEAD = ("| run | camera centre error mm (per camera) | worst mm | calibration RMS px | walking markers RMS mm | "
        "worst flexion deg | worst other angle deg | pipeline s | outcome |\n|---|---|---|---|---|---|---|---|---|")


def session(*_):
    sync = rendered("sync", **SESSION)
    desync = rendered("desync", time_offsets=SESSION_OFFSETS, **SESSION)
    print(f"\nsession: {SESSION}, offsets {SESSION_OFFSETS}")
    runs = [("sync", sync, None), ("uncorrected", desync, {n: 0.0 for n in SESSION_OFFSETS}),
            ("corrected", desync, None)]
    results = {}
    for label, folder, given in runs:
        results[label] = processed(folder, f"run_{label}", offsets=given)
    print(HEAD)
    for label, (run, cmp, seconds, error) in results.items():
        print(_row(label, run, cmp, seconds, error))
    s, cmp, _, _ = results["corrected"]
    cal_rms = {k: _calibration_rms(v[0]) for k, v in results.items()}
    rms = {k: v[1].get("markers", {}).get("rms_mm") for k, v in results.items()}
    cal = {k: np.mean([c["position_mm"] for c in v[1]["calibration"].values()]) for k, v in results.items()}
    print(f"corrected / sync: markers {rms['corrected'] / rms['sync']:.3f}, calibration RMS "
          f"{cal_rms['corrected'] / cal_rms['sync']:.3f}, mean camera-centre error "
          f"{cal['corrected'] / cal['sync']:.3f}; uncorrected / sync: markers "
          f"{rms['uncorrected'] / rms['sync']:.1f}, cameras {cal['uncorrected'] / cal['sync']:.1f}\n")
    _warnings(s, _offsets_rows(s, SESSION_OFFSETS))


def field(*_):
    folder = rendered("field", time_offsets=FIELD_OFFSETS, **FIELD)
    print(f"\nfield: {FIELD}, offsets {FIELD_OFFSETS}")
    results = {"uncorrected": processed(folder, "run_field_uncorrected",
                                        offsets={n: 0.0 for n in FIELD_OFFSETS}),
               "corrected": processed(folder, "run_field")}
    print(HEAD)
    for label, (run, cmp, seconds, error) in results.items():
        print(_row(label, run, cmp, seconds, error))
    s = results["corrected"][0]
    _warnings(s, _offsets_rows(s, FIELD_OFFSETS))
    cmp = results["corrected"][1]
    print("\njoint angles, corrected run, RMS error deg:")
    for joint, angles in cmp.get("joints", {}).items():
        print(f"- {joint}: " + ", ".join(f"{a} {v:.3f}" for a, v in angles.items() if v is not None)
              + f" ({cmp.get('joint_coverage', {}).get(joint, float('nan')):.0f} % of frames)")
    kin = json.loads((s.output / "walking" / "summary.json").read_text()).get("kinematics", {})
    print(f"segments without a pose where their markers seen dilute it: {kin.get('unposed_diluted_frames')}")


if __name__ == "__main__":
    import cv2

    print(f"OpenCV {cv2.__version__}, numpy {np.__version__}")
    parts = sys.argv[1:2] or ["board", "noisy", "markers", "caliscope", "session", "field"]
    seeds = [int(a) for a in sys.argv[2:3]]
    for part in parts:
        {"board": board, "noisy": noisy, "markers": markers, "caliscope": caliscope,
         "session": session, "field": field}[part](*seeds)
