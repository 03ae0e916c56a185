"""Small tags: the whole-pattern fit (capture.tag_pattern) against the edge fit alone.

Run:  python -m benchmarks.tag_pattern [--tags 48] [--session FOLDER]  (from the project root)

1. Accuracy on exact renders (synthetic_images.exact.render_tags: 8 x 8 supersampling, a
   one-module quiet zone on a grey surround, Gaussian blur, noise): DICT_4X4_50 tags of each
   width, tilted up to 0.35 rad, every id once. Per width: the RMS corner error of the edge
   fit and of the pattern fit started from it, and the part of each that depends on the tag's
   id (the same 8 poses rendered with 10 ids: the error minus its mean over the ids).
2. Cost: CPU time per tag of the edge fit and of the pattern fit on the same tags,
   interleaved in one process (best of 5).
3. With ``--session FOLDER`` (a ``markerlab synth`` session): the walking trial detected with
   and without the pattern fit (``pattern_below=0``), CPU time and the detections' error per
   coordinate against the truth's projections, per camera.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from capture.edges import refine_tag_corners  # noqa: E402
from capture.tag_pattern import fit_tag_patterns, tag_pattern  # noqa: E402
from synthetic_images.exact import (  # noqa: E402
    homography_to,
    random_tag_corners,
    render_tags,
    tag_bits,
    tag_corners,
)

DICT = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)


def _render(rng, width, ids, blur, noise, poses=None):
    cell = int(2.2 * width) + 8
    cols = 8
    size = (cols * cell, -(-len(ids) // cols) * cell)
    tags, truth = [], []
    for i, tag_id in enumerate(ids):
        c = ((i % cols + 0.5) * cell, (i // cols + 0.5) * cell)
        corners = (random_tag_corners(rng, c, width, tilt=0.35) if poses is None
                   else poses[i] + np.asarray(c))
        H = homography_to(corners)
        tags.append((tag_bits(DICT, tag_id), H))
        truth.append(tag_corners(H))
    img = render_tags(size, tags, background=110.0, margin=1 / 6)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur)
    img = img * 0.8 + 20 + rng.normal(0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), np.array(truth)


def accuracy(widths, blur=0.6, noise=2.0) -> None:
    print(f"\naccuracy: DICT_4X4_50, blur {blur} px, noise {noise} grey levels; RMS corner error per "
          "coordinate, px (id-dependent part in brackets)")
    print(f"{'width px':>8s} {'px/module':>9s} {'edges':>16s} {'pattern':>16s} {'kept':>6s}")
    for width in widths:
        rng = np.random.default_rng(int(width * 10))
        poses = [random_tag_corners(rng, (0, 0), width, tilt=0.35) for _ in range(8)]
        err = {"edges": [], "pattern": []}
        kept = []
        for tag_id in range(0, 50, 5):
            img, truth = _render(rng, width, [tag_id] * 8, blur, noise, poses=poses)
            start = refine_tag_corners(img, truth + rng.normal(0, 0.3, truth.shape), 4)
            fitted, sigma = fit_tag_patterns(img, start, tag_pattern(DICT, [tag_id] * 8))
            err["edges"].append(start - truth)
            err["pattern"].append(fitted - truth)
            kept.append(np.isfinite(sigma))
        cells = []
        for k in ("edges", "pattern"):
            e = np.array(err[k])                       # (id, pose, 4, 2)
            dep = e - e.mean(axis=0, keepdims=True)
            cells.append(f"{np.sqrt(np.mean(e ** 2)):.4f} ({np.sqrt(np.mean(dep ** 2)):.4f})")
        print(f"{width:8.0f} {width / 6:9.2f} {cells[0]:>16s} {cells[1]:>16s} {np.mean(kept):6.0%}")


def cost(n_tags: int) -> None:
    rng = np.random.default_rng(0)
    widths = rng.uniform(10, 22, n_tags)
    cell = 56
    cols = 8
    tags, truth = [], []
    for i, w in enumerate(widths):
        H = homography_to(random_tag_corners(rng, ((i % cols + 0.5) * cell, (i // cols + 0.5) * cell), w))
        tags.append((tag_bits(DICT, i % 50), H))
        truth.append(tag_corners(H))
    img = render_tags((cols * cell, -(-n_tags // cols) * cell), tags, background=110.0, margin=1 / 6)
    img = np.clip(np.rint(cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.6) * 0.8 + 20
                          + rng.normal(0, 2, img.shape)), 0, 255).astype(np.uint8)
    truth = np.array(truth)
    init = truth + rng.normal(0, 0.3, truth.shape)
    bits = tag_pattern(DICT, np.arange(n_tags) % 50)
    start = refine_tag_corners(img, init, 4)
    fit_tag_patterns(img, start, bits)                 # load the kernel
    best = {"edges": np.inf, "pattern": np.inf}
    for _ in range(5):
        t = time.process_time()
        refine_tag_corners(img, init, 4)
        best["edges"] = min(best["edges"], time.process_time() - t)
        t = time.process_time()
        fit_tag_patterns(img, start, bits)
        best["pattern"] = min(best["pattern"], time.process_time() - t)
    print(f"\ncost: {n_tags} tags 10-22 px, CPU per tag (best of 5): edge fit "
          f"{1e3 * best['edges'] / n_tags:.3f} ms, pattern fit {1e3 * best['pattern'] / n_tags:.3f} ms "
          f"({best['pattern'] / best['edges']:.1f}x the edge fit)")


def session(folder: Path) -> None:
    import warnings

    from calibration.rig import CameraRig
    from capture.app.session import load_session
    from capture.trial_detection import detect_trial
    from synthetic_images.truth import read_projections

    s = load_session(folder)
    rig = CameraRig.load(folder / "truth" / "calibration.toml")
    proj = read_projections(folder / "truth" / "walking" / "projections.npz")
    print(f"\nsession {folder}: walking trial, {len(s.cameras)} cameras")
    for below in (0.0, 4.0):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t = time.process_time()
            det = detect_trial(s.trial_sources("walking"), s.worn(s.marker_set, "walking"), s.dictionary,
                               cameras=rig, progress=False, n_workers=1, pattern_below=below, force=True)
            cpu = time.process_time() - t
        uv = proj["uv"][:, :, [list(proj["labels"]).index(lab) for lab in det.labels]]
        err = det.observations - uv
        px = " ".join(f"{np.sqrt(np.nanmean(err[c] ** 2)):.3f}" for c in range(len(s.cameras)))
        print(f"  pattern_below {below:g}: {cpu:.2f} s CPU, error per coordinate {px} px")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tags", type=int, default=48)
    ap.add_argument("--session", type=Path)
    a = ap.parse_args(argv)
    accuracy([10, 13, 16, 20, 26, 32])
    cost(a.tags)
    if a.session is not None:
        session(a.session)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
