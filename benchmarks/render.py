"""Renderer speed: camera-frames per second at 1280x720, against an unculled baseline.

Run:  python -m benchmarks.render [--frames N] [--full]

1. Per-frame rendering of the walking-trial scene (37 tags and plates, 7 body capsules over
   the cached room) through one camera: the renderer (each object only in its projected
   bounding box) against the same renderer with culling switched off (every object
   intersected with every pixel's ray: naive per-pixel ray casting), in the same process.
2. With ``--full``: wall time of a 4-camera, 200-frame walking trial (PNG-free mp4 session
   with the default calibration and static footage) on 2 worker processes, and of the
   default demo session (``make_session`` defaults).
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from synthetic_images.render import CameraRenderer
from synthetic_images.scene import room
from synthetic_images.session import SessionSpec, _geometry, _trials, make_session


class _Unculled(CameraRenderer):
    """Baseline: no bounding boxes, every object against every pixel."""

    def _box(self, obj):
        H, W = self.xn.shape
        return 0, H, 0, W


def per_frame(n_frames: int) -> dict:
    spec = SessionSpec(frames=n_frames)
    cam = spec.rig()[0]
    static = room(seed=spec.seed, floor_board=spec.floor_board)
    _, _, geo = _geometry(spec, _trials(spec)[1], np.arange(n_frames) / spec.rate)
    out = {}
    for name, cls, frames in (("culled", CameraRenderer, n_frames), ("naive", _Unculled, 2)):
        t0 = time.perf_counter()
        r = cls(cam, supersample=1, static=static)
        t1 = time.perf_counter()
        for i in range(frames):
            r.render(geo.objects(i))
        t2 = time.perf_counter()
        out[name] = {"init_s": t1 - t0, "fps": frames / (t2 - t1)}
    out["ratio"] = out["culled"]["fps"] / out["naive"]["fps"]
    return out


def _cpu() -> float:
    """CPU seconds (user + system) of this process and its finished children."""
    a = resource.getrusage(resource.RUSAGE_SELF)
    b = resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def full_runs() -> dict:
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for key, frames in (("demo", None), ("walk200", 200)):
            kwargs = {} if frames is None else {"frames": frames}
            spec = SessionSpec(**kwargs)
            c0, t0 = _cpu(), time.perf_counter()
            make_session(Path(tmp) / key, processes=2, **kwargs)
            res[f"{key}_s"] = time.perf_counter() - t0
            res[f"{key}_cpu_s"] = _cpu() - c0
            res[f"{key}_camera_frames"] = spec.cameras * (1 + spec.calibration_frames
                                                          + spec.static_frames + spec.frames)
            # peak memory of any worker so far: the demo runs first, so an unchanged figure
            # after the 200-frame walk shows memory flat in the number of frames
            res[f"{key}_rss_MB"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--full", action="store_true")
    args = ap.parse_args(argv)
    r = per_frame(args.frames)
    print(f"1280x720, walking-trial scene, one camera, supersample 1 ({args.frames} frames)")
    print(f"  culled renderer : {r['culled']['fps']:7.2f} camera-frames/s (init {r['culled']['init_s']:.1f} s)")
    print(f"  naive baseline  : {r['naive']['fps']:7.2f} camera-frames/s (init {r['naive']['init_s']:.1f} s)")
    print(f"  speed-up        : {r['ratio']:7.1f} x")
    if args.full:
        f = full_runs()
        for key, what in (("demo", "default demo session"),
                          ("walk200", "4 cameras, 200-frame walk (+ calibration, floor, static)")):
            print(f"{what}, 2 processes: {f[key + '_s']:.1f} s wall, {f[key + '_cpu_s']:.1f} s CPU "
                  f"(= {f[key + '_cpu_s'] / 2:.1f} s on 2 free cores) for "
                  f"{f[key + '_camera_frames']} camera-frames")
        print(f"peak worker memory: {f['demo_rss_MB']:.0f} MB after the demo (100-frame walk), "
              f"{f['walk200_rss_MB']:.0f} MB after the 200-frame walk")
    return 0


if __name__ == "__main__":
    sys.exit(main())
