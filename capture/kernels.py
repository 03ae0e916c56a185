"""The compiled kernels: built once per machine and installed version, then loaded from disk.

Tag-corner refinement (:mod:`capture.edges`, :mod:`capture.tag_pattern`) and triangulation
(:mod:`capture.triangulation_kernels`) run as numba kernels compiled with ``cache=True``: the
first process that calls one after an install or an update compiles it (several seconds of
CPU each) and stores the machine code in ``__pycache__`` beside the source (or
``NUMBA_CACHE_DIR``); later processes load it in a fraction of a second.

Left to themselves, the kernels compile where they are first called: the edge kernel in every
detection worker at once (each worker compiling the same code) and the triangulation kernels
afterwards in the main process, one after the other. :func:`prepare_kernels` is called before
the workers start: it loads the kernels in this process and, when they are not cached yet,
says so in one line and compiles the families side by side (triangulation here, the edge
kernel and the pattern kernel each in a helper process), so the workers then load the tag
kernels from the cache.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

__all__ = ["FAMILIES", "NOTICE", "load_kernels", "prepare_kernels"]

#: The kernel families :func:`prepare_kernels` knows, in the order it loads them.
FAMILIES = ("triangulation", "edges", "patterns")

#: The line said when a kernel has to be compiled.
NOTICE = ("compiling markerlab's kernels for this machine (once after an install or update; "
          "later runs load them from the cache)...")

_LOADED: set[str] = set()
_LOCK = threading.Lock()


def _warm_edges() -> None:
    """Call the edge kernel once on a small white square (the types of every real call)."""
    from capture.edges import refine_tag_corners

    img = np.zeros((40, 40), np.uint8)
    img[10:30, 10:30] = 255
    refine_tag_corners(img, np.array([[[10.0, 10.0], [30.0, 10.0], [30.0, 30.0], [10.0, 30.0]]]), 4)


def _warm_patterns() -> None:
    """Call the whole-pattern fit's kernel (capture.tag_pattern) once on a small tag."""
    import cv2

    from capture.tag_pattern import fit_tag_patterns, tag_pattern

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    img = np.full((48, 48), 255, np.uint8)
    img[6:42, 6:42] = cv2.aruco.generateImageMarker(dictionary, 0, 36)
    corners = np.array([[[5.5, 5.5], [41.5, 5.5], [41.5, 41.5], [5.5, 41.5]]])
    fit_tag_patterns(img, corners, tag_pattern(dictionary, [0]))


def _warm_triangulation() -> None:
    """Triangulate a few points with a small rig of polynomial lenses: every kernel (the
    undistortion, Gauss-Newton, the refit after an outlier view, the covariance)."""
    from calibration.camera import Camera
    from calibration.rig import CameraRig
    from capture.triangulation import triangulate

    cameras = []
    for k, angle in enumerate((-0.6, 0.0, 0.6)):
        c, s = np.cos(angle), np.sin(angle)
        R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about y: facing the origin
        centre = np.array([3.0 * s, 0.0, -3.0 * c])
        rvec = np.array([0.0, angle, 0.0])  # Rodrigues vector of R
        cameras.append(Camera(f"c{k}", (640, 480), [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]],
                              [0.01, -0.001, 1e-4, 2e-4, 0.0], rvec, -R @ centre))
    rig = CameraRig(cameras)
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.2, 0.1], [0.2, -0.1, 0.0], [0.0, 0.1, -0.2]])
    obs = np.stack([cam.project(points) for cam in rig])
    obs[2, 0] += 40.0   # an outlier view: the refit
    obs[1, 3] = np.nan  # a point seen twice
    triangulate(rig, obs)


_WARM: dict[str, Callable[[], None]] = {"triangulation": _warm_triangulation, "edges": _warm_edges,
                                        "patterns": _warm_patterns}


def _numba_event():
    try:
        from numba.core import event
    except ImportError:  # numba absent: the array code runs, nothing to compile
        return None
    return event


def _helper(families: list[str]) -> subprocess.Popen | None:
    """A helper process that loads (compiling) `families`, or None if it cannot start."""
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    code = f"from capture.kernels import _WARM\nfor f in {families!r}:\n    _WARM[f]()\n"
    try:
        return subprocess.Popen([sys.executable, "-c", code], env=env, stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except OSError:
        return None


def load_kernels(families: Iterable[str]) -> None:
    """Call the kernels of `families` once in this process (compiling any not cached), with
    no helper processes: for a detection worker, whose kernels :func:`prepare_kernels` has
    cached before it started."""
    for family in families:
        _WARM[family]()


def prepare_kernels(families: Iterable[str] = FAMILIES, *,
                    notice: Callable[[str], None] | None = None) -> bool:
    """Load the compiled kernels of `families` in this process, compiling any not cached yet.

    Parameters
    ----------
    families : iterable of {"triangulation", "edges", "patterns"}
        The kernels wanted (default: all, in :data:`FAMILIES` order).
    notice : callable, optional
        Called once with :data:`NOTICE` when a compilation starts; by default the line is
        logged (INFO) on the ``markerlab`` logger.

    Returns
    -------
    bool
        Whether anything was compiled.

    Notes
    -----
    When the first family needs compiling, the others are compiled at the same time, each by
    a helper process of its own, which leaves it in the cache; this process then loads them.
    Without numba (or with the kernels already loaded here) nothing happens.
    """
    families = set(families)
    wanted = [f for f in FAMILIES if f in families]
    unknown = families - set(FAMILIES)
    if unknown:
        raise ValueError(f"Unknown kernel families {sorted(unknown)}; expected some of {list(FAMILIES)}.")
    event = _numba_event()
    if event is None:
        return False
    say = notice or logging.getLogger("markerlab").info
    with _LOCK:
        todo = [f for f in wanted if f not in _LOADED]
        if not todo:
            return False
        state = {"compiled": False, "helpers": {}, "current": 0}

        class _OnCompile(event.Listener):
            def on_start(self, ev):
                if state["compiled"]:
                    return
                state["compiled"] = True
                say(NOTICE)
                for family in todo[state["current"] + 1:]:  # those after the one compiling here
                    state["helpers"][family] = _helper([family])

            def on_end(self, ev):
                pass

        with event.install_listener("numba:compile", _OnCompile()):
            for k, family in enumerate(todo):
                state["current"] = k
                helper = state["helpers"].get(family)
                if helper is not None:
                    helper.wait()  # it has compiled this one: load it from the cache
                _WARM[family]()
        _LOADED.update(todo)
        return state["compiled"]
