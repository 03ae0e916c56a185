"""The ``markerlab`` command line: one console script with subcommands.

Each subcommand is a thin call into the library. User mistakes (a missing
file, a malformed session, bad data) end with one clear message on stderr and
a non-zero exit code, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from kinematics.validation import MarkerlabError

__all__ = ["main"]

EXIT_USER_ERROR = 2


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("markerlab")
    except PackageNotFoundError:  # running from a source tree
        return "unknown"


def _cmd_demo(args: argparse.Namespace) -> int:
    print("markerlab demo: renders a synthetic 4-camera session and measures the pipeline against its truth.")
    print("Ready so far:")
    import importlib.util

    for module, what in [
        ("kinematics.angles", "joint kinematics"),
        ("calibration.camera", "camera model"),
        ("capture.trajectories", "marker trajectories and C3D/TRC/CSV files"),
        ("synthetic_images.render", "renderer"),
        ("capture.triangulation", "triangulation"),
    ]:
        state = "yes" if importlib.util.find_spec(module) is not None else "not yet"
        print(f"  {what:45s} {state}")
    return 0


Command = Callable[[argparse.Namespace], int]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="markerlab",
        description="Camera-based marker motion capture: calibrate, track, compute joint angles.",
    )
    parser.add_argument("--version", action="version", version=f"markerlab {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    demo = sub.add_parser("demo", help="render a synthetic session, process it, compare with the truth")
    demo.add_argument("out", nargs="?", default="markerlab-demo", help="output folder")
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Command | None = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return EXIT_USER_ERROR
    try:
        return int(func(args) or 0)
    except (MarkerlabError, FileNotFoundError, PermissionError) as exc:
        print(f"markerlab {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
