"""Speed of the model layer (default lower-limb model) against a per-frame loop, in the same run.

    python -m benchmarks.model [--frames 20000] [--loop-frames 200]

Times, for one walking trial of `--frames` frames of the synthetic lower-limb subject (tag
clusters with corners, medial markers removed so that thighs and shanks come from their
clusters through the static offsets):

* ``CalibratedModel.skeletal_poses`` + ``joint_angles`` on the whole trial at once;
* the same two calls frame by frame (a Python loop over frames, the way a naive
  implementation would do it), on `--loop-frames` frames, scaled to `--frames`.

The vectorised time is the best of 3 runs; the results of both are compared.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from kinematics.model import load_model
from tests.kinematics._lower_limb_subject import subject


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--loop-frames", type=int, default=200)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    model = load_model()
    static, _, _ = subject(10, rng, angle_scale=1.0)
    cal = model.calibrate(static)
    walk, _, _ = subject(args.frames, rng)
    walk = {k: v for k, v in walk.items() if k[1:] not in ("MFE", "MMA")}

    def vectorised():
        return cal.joint_angles(cal.skeletal_poses(walk), degrees=True)

    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        out = vectorised()
        best = min(best, time.perf_counter() - t0)

    n_loop = min(args.loop_frames, args.frames)
    t0 = time.perf_counter()
    loop = [cal.joint_angles(cal.skeletal_poses({k: v[i:i + 1] for k, v in walk.items()}), degrees=True)
            for i in range(n_loop)]
    t_loop = (time.perf_counter() - t0) * args.frames / n_loop
    diff = max(np.nanmax(np.abs(np.concatenate([f[j] for f in loop]) - out[j][:n_loop]))
               for j in out)
    print(f"# {platform.python_version()} numpy {np.__version__}, {args.frames} frames, "
          f"{len(walk)} markers")
    print(f"model poses + angles, vectorised: {best * 1e3:.1f} ms "
          f"({best / args.frames * 1e6:.2f} us/frame)")
    print(f"per-frame loop (scaled from {n_loop} frames): {t_loop * 1e3:.0f} ms")
    print(f"ratio loop / vectorised: {t_loop / best:.0f}x; max difference {diff:.1e} deg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
