"""The ``markerlab`` command line: one console script with subcommands.

Each subcommand is a thin call into the library:

- ``markerlab calibrate SESSION``: cameras and lab frame -> ``output/calibration.toml``;
- ``markerlab track SESSION [--trial NAME]``: markers of every (or one) trial ->
  ``output/<trial>/markers.c3d``, ``.trc``, ``.csv`` and ``summary.json``;
- ``markerlab run SESSION [--only STEP] [--trial NAME]``: everything, resuming where a
  previous run stopped, and ``output/report.html``;
- ``markerlab kinematics MARKERS --static STATIC [--model MODEL]``: joint angles from
  marker files of any system (C3D, TRC, CSV); ``--model plugingait`` computes Vicon Plug-in
  Gait from the raw markers (subject measurements from the static C3D's PROCESSING group, or
  ``--subject FILE``);
- ``markerlab batch SESSION... [--scheduler ADDRESS] [--workers N]``: many sessions as one Dask
  task graph (docs/batch.md), with a ``batch_summary.json`` / ``.csv``;
- ``markerlab report SESSION``: rebuild ``output/report.html``;
- ``markerlab demo [OUT]``: render a synthetic session, process it, compare with its truth;
- ``markerlab board make|check``, ``markerlab synth`` (when installed).

User mistakes (a missing file, a malformed session, bad data) end with one clear message on
stderr and a non-zero exit code, never a traceback. Session commands log to
``output/markerlab.log``; ``--quiet`` silences the console (errors are still printed).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from kinematics.validation import MarkerlabError

__all__ = ["main", "build_parser"]

EXIT_USER_ERROR = 2
LOG_FILE = "markerlab.log"

log = logging.getLogger("markerlab")


def _version() -> str:
    from capture.app.pipeline import markerlab_version

    return markerlab_version()


# --------------------------------------------------------------------------- logging


class _Logging:
    """Console and log-file handlers on the ``markerlab`` logger for one command.

    ``warnings.warn`` messages go to the same handlers as one line (no source line). What
    FFmpeg wrote while a video was read (the ``markerlab.ffmpeg`` logger,
    :mod:`capture.sources`) goes to the log file only.
    """

    def __init__(self, quiet: bool):
        import warnings

        self.file: logging.Handler | None = None
        self.console: logging.Handler | None = None
        log.setLevel(logging.INFO)
        log.propagate = False
        if not quiet:
            self.console = logging.StreamHandler(sys.stderr)
            self.console.setFormatter(logging.Formatter("%(message)s"))
            self.console.addFilter(lambda record: not record.name.startswith("markerlab.ffmpeg"))
            log.addHandler(self.console)
        self._showwarning = warnings.showwarning
        warnings.showwarning = lambda message, *rest, **kw: log.warning("warning: %s", message)

    def to_file(self, out: Path) -> None:
        """Also log to ``<out>/markerlab.log`` (appended)."""
        if self.file is not None:
            return
        out.mkdir(parents=True, exist_ok=True)
        self.file = logging.FileHandler(out / LOG_FILE, encoding="utf-8")
        self.file.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        log.addHandler(self.file)

    def error(self, text: str) -> None:
        """Print an error on stderr (once) and record it in the log file."""
        print(text, file=sys.stderr)
        if self.file is not None:
            self.file.emit(log.makeRecord(log.name, logging.ERROR, "", 0, text, None, None))

    def close(self) -> None:
        import warnings

        warnings.showwarning = self._showwarning
        for h in (self.console, self.file):
            if h is not None:
                log.removeHandler(h)
                h.close()


# --------------------------------------------------------------------------- commands


def _session(args: argparse.Namespace):
    from capture.app.session import load_session

    session = load_session(args.session)
    if getattr(args, "exclude_camera", None):
        session = session.exclude(args.exclude_camera)
    changes = {}
    for opt in ("min_cameras", "max_gap", "workers", "axes"):
        value = getattr(args, opt, None)
        if value is not None:
            changes[opt] = value
    if getattr(args, "common_frames", False):
        changes["common_frames"] = True
    cutoff = getattr(args, "cutoff", None)
    if cutoff is not None:
        changes["cutoff"] = None if cutoff <= 0 else cutoff
    if changes:
        session = session.with_processing(**changes)
    _check_cutoff(session.processing.cutoff, session.rate, f"the frame rate of {session.path}")
    args.logging.to_file(session.output)
    log.info("markerlab %s %s: session %s", _version(), args.command, session.path)
    return session


def _check_cutoff(cutoff: float | None, rate: float, where: str) -> None:
    """A low-pass cut-off must lie below the Nyquist frequency (checked before any work)."""
    if cutoff is not None and cutoff >= rate / 2:
        raise MarkerlabError(f"The low-pass cut-off {cutoff:g} Hz is not below half the {rate:g} Hz "
                             f"frame rate ({where}). Likely fix: a lower --cutoff (or --cutoff 0: no "
                             "filter).")


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from capture.app.pipeline import run_session

    session = _session(args)
    rig = run_session(session, only="calibrate", progress=not args.quiet, force=args.force)["rig"]
    _say(args, f"calibrated {len(rig)} cameras -> {session.output / 'calibration.toml'} (lab metres)")
    return 0


def _cmd_track(args: argparse.Namespace) -> int:
    from capture.app.pipeline import run_session

    session = _session(args)
    trials = [args.trial] if args.trial else None
    result = run_session(session, only="track", trials=trials, progress=not args.quiet, force=args.force,
                         calibration=args.calibration)
    for trial, traj in result["trajectories"].items():
        _say(args, f"{trial}: {traj.n_markers} markers x {traj.n_frames} frames -> "
                   f"{session.output / trial / 'markers.c3d'} (.trc, .csv)")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from capture.app.pipeline import run_session

    session = _session(args)
    trials = [args.trial] if args.trial else None
    result = run_session(session, only=args.only, trials=trials, progress=not args.quiet, force=args.force,
                         calibration=args.calibration)
    _say(args, f"report: {result['report']}")
    return 0


def _cmd_batch(args: argparse.Namespace) -> int:
    from capture.app.batch import run_batch

    processing = {k: getattr(args, k) for k in ("min_cameras", "max_gap") if getattr(args, k) is not None}
    if args.cutoff is not None:
        processing["cutoff"] = None if args.cutoff <= 0 else args.cutoff
    result = run_batch(args.sessions, scheduler=args.scheduler, workers=args.workers, only=args.only,
                       force=args.force, processing=processing, summary=args.summary, progress=not args.quiet,
                       say=lambda line: _say(args, line))
    failed = [s for s in result.sessions if not s.ok]
    _say(args, f"{len(result.sessions) - len(failed)} of {len(result.sessions)} sessions done, {len(failed)} "
               f"failed, in {result.seconds:.1f} s on {result.workers} workers ({result.tasks} tasks); "
               f"summary: {result.summary}")
    for s in failed:
        args.logging.error(f"markerlab batch: {s.path}: failed at {s.step or 'start'}: {s.error}")
    return 0 if result.ok else 1


def _cmd_report(args: argparse.Namespace) -> int:
    from capture.app.report import write_report

    session = _session(args)
    _say(args, f"report: {write_report(session)}")
    return 0


def _cmd_kinematics(args: argparse.Namespace) -> int:
    from capture.app.pipeline import kinematics_from_files
    from capture.app.session import Processing
    from kinematics.registry import choose_model

    choice = choose_model(args.model)
    if not choice.is_plugingait:
        given = [opt for opt, value in (("--subject", args.subject), ("--marker-diameter", args.marker_diameter),
                                        ("--flat-foot", args.flat_foot)) if value is not None]
        if given:
            raise MarkerlabError(f"{', '.join(given)}: Plug-in Gait's subject options, but the model is "
                                 f"{choice.describe()}. Likely fix: add --model plugingait, or leave them out.")
    cutoff = "auto" if args.cutoff is None else (None if args.cutoff <= 0 else args.cutoff)
    max_gap = Processing().max_gap if args.max_gap is None else args.max_gap
    kin, out = kinematics_from_files(
        args.markers, args.static, model=args.model, out=args.out, max_gap=max_gap, cutoff=cutoff,
        subject=args.subject,
        marker_diameter=None if args.marker_diameter is None else args.marker_diameter / 1000.0,
        flat_foot=args.flat_foot)
    _say(args, f"{len(kin.angles)} joint angles x {len(kin.times)} frames -> {out} "
               "(angles.mot, angles.csv in degrees; poses.npz)")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from capture.app.demo import run_demo

    if args.colours != 1 and args.markers != "spheres":
        raise MarkerlabError(f"--colours {args.colours} is for --markers spheres (colour groups of identical "
                              f"spheres), got --markers {args.markers}, which gives each marker its own tag or "
                              "colour. Likely fix: add --markers spheres, or leave out --colours.")
    result = run_demo(args.out, markers=args.markers, colours=args.colours, quick=args.quick,
                      progress=not args.quiet, json_summary=args.json, axes=args.axes or "lab",
                      log_to=args.logging.to_file, model=args.model)
    print(result["table"])
    if args.json:
        print(f"summary: {Path(args.out) / 'summary.json'}")
    output = Path(result["output"])
    _say(args, "")
    _say(args, f"session: {result['session']} (session.toml, the rendered footage, truth/)")
    _say(args, f"outputs: {output} (calibration.toml; per trial markers.c3d, .trc, .csv, "
               "angles.mot, .csv, plots)")
    _say(args, f"report:  {result['report']}")
    _say(args, f"log:     {output / LOG_FILE}")
    return 0 if result["ok"] else 1


def _say(args: argparse.Namespace, text: str) -> None:
    if not args.quiet:
        print(text)


Command = Callable[[argparse.Namespace], int]


def _whole(low: int, what: str) -> Callable[[str], int]:
    """An argparse type: a whole number >= `low`."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, a whole number >= {low}, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected {what}, a whole number >= {low}, got {value}")
        return value
    return parse


def _frequency(text: str) -> float:
    """An argparse type: a cut-off frequency >= 0 Hz (0 = no filter)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a frequency in Hz (0 = no filter), got {text!r}") from None
    if not (value >= 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a frequency >= 0 Hz (0 = no filter), got {text}")
    return value


def _millimetres(text: str) -> float:
    """An argparse type: a length > 0 in millimetres."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a length in millimetres, got {text!r}") from None
    if not (0 < value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a length > 0 in millimetres, got {text}")
    return value


def _processing_options(p: argparse.ArgumentParser, *, workers: bool = True) -> None:
    g = p.add_argument_group("processing")
    g.add_argument("--min-cameras", type=_whole(2, "a number of cameras"), default=None,
                   help="cameras needed to triangulate a marker (2)")
    g.add_argument("--max-gap", type=_whole(0, "a number of frames"), default=None,
                   help="longest gap filled, frames (3)")
    g.add_argument("--cutoff", type=_frequency, default=None,
                   help="low-pass cut-off of the marker paths, Hz (12; 0 = no filter)")
    if workers:
        g.add_argument("--workers", type=_whole(1, "a number of processes"), default=None,
                       help="detection processes (all cores)")
    _axes_option(g)


def _axes_option(p) -> None:
    g = p.add_argument_group("files") if isinstance(p, argparse.ArgumentParser) else p
    g.add_argument("--axes", choices=["lab", "opensim"], default=None,
                   help="axes of markers.c3d and markers.trc: the lab frame, Z up (lab), or "
                        "OpenSim's ground frame, Y up (opensim: x = X, y = Z, z = -Y of the lab; "
                        "docs/opensim.md)")


def _media_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("recordings")
    g.add_argument("--exclude-camera", metavar="NAME", action="append", default=None,
                   help="leave this camera out of every step (repeatable; session.toml: exclude_cameras)")
    g.add_argument("--common-frames", action="store_true",
                   help="when the cameras' frame counts differ, use the frames every camera has "
                        "(default: stop, naming the camera and the missing frames)")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bars or messages (errors only)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="markerlab",
        description="Camera-based marker motion capture: calibrate, track, compute joint angles.",
    )
    parser.add_argument("--version", action="version", version=f"markerlab {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    def session_command(name: str, help: str, func: Command, *, trial_help: str | None = None,
                        calibration_help: str | None = None, force_help: str, processing: bool = True):
        p = sub.add_parser(name, help=help)
        p.add_argument("session", metavar="SESSION", help="session folder (holding session.toml)")
        if trial_help:
            p.add_argument("--trial", metavar="NAME", help=trial_help)
        if calibration_help:
            p.add_argument("--calibration", metavar="FILE", help=calibration_help)
        p.add_argument("--force", action="store_true", help=force_help)
        _media_options(p)
        if processing:
            _processing_options(p)
        _common(p)
        p.set_defaults(func=func)
        return p

    session_command("calibrate", "calibrate the cameras of a session (output/calibration.toml)", _cmd_calibrate,
                    force_help="calibrate again even if up to date", processing=False)
    session_command("track", "detect, triangulate, fill and filter the markers of the trials", _cmd_track,
                    trial_help="only this trial", calibration_help="use this calibration.toml instead of output/'s",
                    force_help="track again even if up to date")
    run = session_command("run", "the whole pipeline: calibrate, track, kinematics, report", _cmd_run,
                          trial_help="only this trial (and the static trial)",
                          calibration_help="use this calibration.toml instead of calibrating",
                          force_help="rerun every step even if up to date")
    run.add_argument("--only", choices=["calibrate", "track", "kinematics"], help="run one step only")

    _add_batch_command(sub)
    _add_kinematics_command(sub)

    rep = sub.add_parser("report", help="rebuild output/report.html of a session")
    rep.add_argument("session", metavar="SESSION")
    _common(rep)
    rep.set_defaults(func=_cmd_report)

    _add_demo_command(sub)

    from capture.app.cli_board import add_board_commands
    from capture.app.cli_synth import add_synth_command

    add_board_commands(sub)
    add_synth_command(sub)
    return parser


def _add_batch_command(sub) -> None:
    """``markerlab batch``: many sessions as one Dask task graph."""
    batch = sub.add_parser("batch", help="many sessions on Dask (local processes or a cluster), as `run` does each")
    batch.add_argument("sessions", nargs="+", metavar="SESSION",
                       help="session folders, folders of sessions, or text files listing them")
    batch.add_argument("--scheduler", metavar="ADDRESS", default=None,
                       help="Dask scheduler address (tcp://host:8786) or scheduler file (.json); default: a "
                            "local cluster")
    batch.add_argument("--workers", type=_whole(1, "a number of processes"), default=None,
                       help="worker processes of the local cluster (the cores)")
    batch.add_argument("--only", choices=["calibrate", "track", "kinematics"], help="run one step only")
    batch.add_argument("--force", action="store_true", help="rerun every step even if up to date")
    batch.add_argument("--summary", metavar="FILE", default="batch_summary.json",
                       help="the batch summary (and .csv beside it); default batch_summary.json")
    _processing_options(batch, workers=False)
    _common(batch)
    batch.set_defaults(func=_cmd_batch)


def _add_kinematics_command(sub) -> None:
    """``markerlab kinematics``: joint angles from the marker files of any system."""
    kin = sub.add_parser(
        "kinematics", help="joint angles from marker files (C3D, TRC or CSV) of any system",
        description="Joint angles from the marker files of any system: the model is calibrated on the "
                    "static trial, then the dynamic trial's angles are written to angles.mot and "
                    "angles.csv (degrees), with poses.npz and model_calibration.toml.",
        epilog="Plug-in Gait (--model plugingait, docs/plugingait.md): the subject's measurements come "
               "from the static C3D's PROCESSING group (Vicon writes them there); the C3D does not store "
               "the marker diameter and the flat-foot option: give them with --marker-diameter and "
               "--flat-foot. Without PROCESSING values, --subject FILE (an example: "
               "kinematics/models/plugingait_subject.toml). Vicon's marker paths are already filtered, so "
               "with --model plugingait no low-pass is applied unless --cutoff is given; the angles then "
               "match Vicon's own.")
    kin.add_argument("markers", metavar="MARKERS", help="the dynamic trial's marker file (C3D, TRC or CSV)")
    kin.add_argument("--static", required=True, metavar="STATIC", help="the static trial's marker file")
    kin.add_argument("--model", metavar="MODEL", default=None,
                     help="'default' (markerlab's lower-limb model), 'plugingait' (Vicon Plug-in Gait from "
                          "the raw markers), or a model TOML file (default: 'default')")
    kin.add_argument("--out", metavar="DIR", default=None, help="output folder (default: <markers>_kinematics)")
    kin.add_argument("--max-gap", type=_whole(0, "a number of frames"), default=None,
                     help="longest gap filled, frames (3)")
    kin.add_argument("--cutoff", type=_frequency, default=None,
                     help="low-pass cut-off of the marker paths, Hz (12; with --model plugingait none; "
                          "0 = no filter)")
    pig = kin.add_argument_group("Plug-in Gait (--model plugingait)")
    pig.add_argument("--subject", metavar="FILE", default=None,
                     help="subject measurements (TOML, millimetres) instead of the static C3D's PROCESSING "
                          "group")
    pig.add_argument("--marker-diameter", metavar="MM", type=_millimetres, default=None,
                     help="marker diameter with PROCESSING measurements, mm (14, Vicon's default)")
    pig.add_argument("--flat-foot", action=argparse.BooleanOptionalAction, default=None,
                     help="flat-foot option with PROCESSING measurements: the soles are flat on the floor in "
                          "the static trial (off)")
    _common(kin)
    kin.set_defaults(func=_cmd_kinematics)


def _add_demo_command(sub) -> None:
    """``markerlab demo``: render a session, process it, compare with the truth."""
    demo = sub.add_parser("demo", help="render a synthetic session, process it, compare with the truth")
    demo.add_argument("out", nargs="?", default="markerlab-demo",
                      help="demo folder; the session is rendered into OUT/session and processed into "
                           "OUT/session/output (default: ./markerlab-demo)")
    demo.add_argument("--markers", choices=["aruco", "colour", "spheres"], default="aruco",
                      help="landmark markers: ArUco tags or coloured spheres (clusters are tags); spheres: "
                           "identical spheres on every marker, labelled from the model and the static trial")
    demo.add_argument("--colours", type=int, choices=(1, 2, 3, 4), default=1, metavar="N",
                      help="--markers spheres: colour groups, 1 (white) to 4 (1)")
    demo.add_argument("--model", choices=["default", "plugingait"], default="default",
                      help="markerlab's lower-limb model and marker set (default), or Vicon Plug-in Gait's "
                           "lower-body markers as tags and its angles against Plug-in Gait on the true "
                           "marker paths (plugingait, with --markers aruco; 1280 x 720 even with --quick)")
    demo.add_argument("--json", action="store_true", help="also write OUT/summary.json")
    demo.add_argument("--quick", action="store_true", help="a smaller session (960 x 540, 40 walking frames)")
    _axes_option(demo)
    _common(demo)
    demo.set_defaults(func=_cmd_demo)


class Terminated(BaseException):
    """SIGTERM (or SIGHUP) arrived: unwind like Ctrl-C, so that every ``finally`` runs (worker
    processes stopped, temporary files removed) before the process exits."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _on_signals(exiting: bool):
    """Handle SIGINT, SIGTERM and SIGHUP for one command; return a function that puts the
    previous handlers back.

    The first of them raises (``KeyboardInterrupt`` for SIGINT, :class:`Terminated` for the
    others) and from then on all three are ignored, so that the cleanup (``finally`` blocks:
    worker processes killed, the session lock released) runs to its end and the command exits
    with its one line and its exit code however often Ctrl-C is pressed (Ctrl-\\, SIGQUIT,
    still ends it at once). With `exiting` (the console script, which exits when the command
    returns) they then stay ignored until the process has exited; otherwise the returned
    function restores the previous handlers. A signal ignored when the command starts
    (``nohup``; SIGINT in a background job) stays ignored. Signals are only handled in the
    main thread, where Python delivers them.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    ours = [getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n)]
    previous = {}
    received = []

    def first(signum, _frame):
        received.append(signum)
        for s in previous:
            signal.signal(s, signal.SIG_IGN)
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise Terminated(signum)

    for s in ours:
        current = signal.getsignal(s)
        if current is signal.SIG_IGN or (s == signal.SIGINT and current is not signal.default_int_handler):
            continue
        previous[s] = signal.signal(s, first)

    def restore():
        if exiting and received:
            return
        for s, handler in previous.items():
            signal.signal(s, handler)

    return restore


def _signal_cause(exc: BaseException) -> BaseException | None:
    """The KeyboardInterrupt or Terminated behind `exc` (its chain of causes), if any: a signal
    handled while an extension module runs Python code (numba boxing a result, say) reaches
    the caller as a SystemError caused by it."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, (KeyboardInterrupt, Terminated)):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the exit code.

    Exit codes: 0 done, 1 a check that did not pass (``board check``, a demo beyond its
    targets), 2 a user error (one line on stderr: what, and the likely fix), 130 interrupted
    (Ctrl-C), 128 + the signal number when terminated (143 for SIGTERM, 129 for SIGHUP).
    An interrupted or terminated command prints one line and has stopped its worker
    processes (:mod:`capture.workers`) before it returns; repeated signals during that cleanup
    are ignored (:func:`_on_signals`).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Command | None = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return EXIT_USER_ERROR
    if not hasattr(args, "quiet"):
        args.quiet = False
    args.logging = _Logging(args.quiet)
    restore = _on_signals(exiting=argv is None)
    try:
        try:
            return int(func(args) or 0)
        except SystemError as exc:      # a signal's exception raised inside an extension's callback
            cause = _signal_cause(exc)
            if cause is None:
                raise
            raise cause from None
    except (MarkerlabError, FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError) as exc:
        args.logging.error(f"markerlab {args.command}: error: {exc}")
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        args.logging.error(f"markerlab {args.command}: interrupted")
        return 130
    except Terminated as exc:
        args.logging.error(f"markerlab {args.command}: terminated (signal {exc.signum})")
        return 128 + exc.signum
    finally:
        restore()
        args.logging.close()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
