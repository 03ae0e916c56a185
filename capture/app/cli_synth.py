"""The ``markerlab synth`` subcommand: render a synthetic session folder with its truth."""

from __future__ import annotations

import argparse

__all__ = ["add_synth_command"]


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1280x720, got {text!r}") from None
    return w, h


def _noise(text: str):
    """``SIGMA`` (every camera) or ``NAME=SIGMA[,NAME=SIGMA...]`` (those cameras) -> float or dict."""
    try:
        if "=" not in text:
            return float(text)
        return {k.strip(): float(v) for k, v in (item.split("=") for item in text.split(","))}
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected grey levels such as 2.0, or camera=levels such "
                                         f"as cam_02=8, got {text!r}") from None


def _camera_values(text: str) -> tuple[float | None, dict]:
    """``VALUE`` and/or ``CAM=VALUE`` pairs, comma-separated: (the bare value or None, {camera: value})."""
    default, named = None, {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, eq, value = item.rpartition("=")
        try:
            number = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number or CAMERA=NUMBER, got {item!r}") from None
        if eq:
            named[name.strip()] = number
        else:
            default = number
    return default, named


def _time_offsets(text: str) -> dict:
    default, named = _camera_values(text)
    if default is not None:
        raise argparse.ArgumentTypeError(f"expected CAMERA=SECONDS pairs such as cam_01=0.008, got {text!r}")
    return named


#: Sub-frames rendered per millisecond of motion-blur exposure (and one more).
SUBFRAMES_PER_MS = 1.0


def _cmd_synth(args: argparse.Namespace) -> int:
    from synthetic_images.session import make_session

    options = {}
    if args.time_offsets:
        options["time_offsets"] = args.time_offsets
    if args.blur is not None:
        default, named = args.blur
        if not named:
            options["blur"] = default
        else:      # the bare value for the cameras not named (else the session's default)
            every = {} if default is None else {f"cam_{k:02d}": default for k in range(args.cameras)}
            options["blur"] = {**every, **named}
    if args.motion_blur:
        options["exposure"] = args.motion_blur / 1000.0
        options["motion_blur"] = max(3, int(round(SUBFRAMES_PER_MS * args.motion_blur)) + 1)
    if args.calibration_burst:
        options["calibration_burst"] = args.calibration_burst
    if args.jpeg_quality is not None:
        options["jpeg_quality"] = args.jpeg_quality
    if args.model != "default":
        options["model"] = args.model
    out = make_session(args.out, cameras=args.cameras, size=args.size, frames=args.frames,
                       seed=args.seed, noise=args.noise, markers=args.markers, images=args.images,
                       static_frames=args.static_frames, calibration_frames=args.calibration_frames,
                       overwrite=args.overwrite, processes=args.processes, progress=not args.quiet,
                       colours=args.colours, reflective=args.reflective, cluster_tags=args.cluster_tags,
                       **options)
    if not args.quiet:
        print(f"wrote {out} (session.toml, calibration/, floor/, trials/, truth/)")
    return 0


def add_synth_command(subparsers) -> argparse.ArgumentParser:
    """Register ``markerlab synth OUT [...]`` on an argparse subparsers object.

    Returns the new subparser (its ``func`` default runs the command and returns the exit
    code); :class:`~kinematics.validation.MarkerlabError` from bad options propagates to the
    caller's handler.
    """
    p = subparsers.add_parser("synth", help="render a synthetic multi-camera session with ground truth",
                              description="Render a synthetic marker motion-capture session (calibration "
                                          "footage, floor board, static and walking trials) with its "
                                          "complete ground truth; see docs/session.md.")
    p.add_argument("out", help="session folder to create")
    p.add_argument("--cameras", type=int, default=4, metavar="N", help="number of cameras, 2..12 (4)")
    p.add_argument("--frames", type=int, default=100, metavar="F", help="walking-trial frames (100)")
    p.add_argument("--static-frames", type=int, default=5, metavar="F", help="static-trial frames (5)")
    p.add_argument("--calibration-frames", type=int, default=60, metavar="F",
                   help="frames of calibration footage (60)")
    p.add_argument("--size", type=_size, default=(1280, 720), metavar="WxH", help="image size (1280x720)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (0)")
    p.add_argument("--noise", type=_noise, default=2.0, metavar="SIGMA",
                   help="sensor noise, grey levels (2.0; 0 for clean images); NAME=SIGMA[,...] "
                        "sets it per camera (e.g. cam_02=8), the others keeping 2.0")
    p.add_argument("--blur", type=_camera_values, default=None, metavar="SIGMA[,CAM=SIGMA]",
                   help="defocus, Gaussian sigma in px, for every camera and/or per camera, e.g. "
                        "cam_02=1.2 (0.6)")
    p.add_argument("--motion-blur", type=float, default=0.0, metavar="MS",
                   help="exposure time of motion blur, milliseconds (0: none)")
    p.add_argument("--jpeg-quality", type=int, default=None, metavar="Q",
                   help="JPEG-compress every image at quality Q (1..100) before writing it")
    p.add_argument("--time-offsets", type=_time_offsets, default=None, metavar="CAM=S[,CAM=S]",
                   help="exposure offsets of unsynchronised cameras against the common clock, seconds, "
                        "e.g. cam_01=0.008,cam_02=-0.012 (the truth stays at the common instants)")
    p.add_argument("--calibration-burst", type=int, default=0, metavar="N",
                   help="film the calibration footage in bursts of N consecutive frames "
                        "(0: a time-lapse; bursts let time offsets be estimated from the board)")
    p.add_argument("--images", action="store_true", help="PNG folders instead of mp4 videos")
    p.add_argument("--markers", choices=("aruco", "colour", "spheres"), default="aruco",
                   help="landmark markers: ArUco tags or coloured spheres (clusters are tags for both); "
                        "spheres: identical spheres on every marker, as commercial systems use (aruco)")
    p.add_argument("--colours", type=int, choices=(1, 2, 3, 4), default=1, metavar="N",
                   help="--markers spheres: colour groups, 1 (white) to 4 (1)")
    p.add_argument("--reflective", action="store_true",
                   help="--markers spheres: retro-reflective spheres, filmed under ring lights (bright on dark)")
    p.add_argument("--cluster-tags", action="store_true",
                   help="--markers spheres: ArUco tag plates as clusters, spheres on the landmarks only")
    p.add_argument("--model", choices=("default", "plugingait"), default="default",
                   help="the marker set worn and the model session.toml names: markerlab's lower-limb "
                        "model (default) or Vicon Plug-in Gait's lower-body markers as tags, with the "
                        "subject's measurements in subject.toml (plugingait, with --markers aruco; "
                        "docs/plugingait.md)")
    p.add_argument("--processes", type=int, default=None, metavar="P",
                   help="worker processes (default: up to 2)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing session folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_synth)
    return p


