"""Fixtures shared by the whole suite, and the ``slow`` marker.

The end-to-end tests need rendered sessions (synthetic_images.make_session), which take tens
of seconds each. Each one is rendered once per test run, by a session-scoped fixture below, and
never modified: a test that writes into a session works on a copy (``shutil.copytree``, which
keeps the modification times, so the copy's finished steps stay fresh).

Every test that uses one of these sessions (directly or through another fixture) is marked
``slow`` here, so ``pytest -m "not slow"`` is a quick loop without them; the plain
``python -m pytest`` (README.md, CI) runs everything.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.data import CLI_SESSION, RIG_SESSION, SPHERES_SESSION

#: The session fixtures below; a test that uses any of them is an end-to-end test.
RENDERED_SESSIONS = ("aruco_session", "colour_session", "rig_session", "spheres_session", "spheres3_session")
#: Session fixtures that several test files use: their files run on one pytest-xdist worker.
SHARED_SESSIONS = ("aruco_session", "colour_session")


def _render(factory, name: str, **kwargs) -> Path:
    from synthetic_images.session import make_session

    return make_session(factory.mktemp(name) / "session", **kwargs)


@pytest.fixture(scope="session")
def aruco_session(tmp_path_factory) -> Path:
    """The command-line tests' session (tests.data.CLI_SESSION) with ArUco landmark tags.
    Never modified: copy it to write into it."""
    return _render(tmp_path_factory, "aruco", markers="aruco", processes=2, **CLI_SESSION)


@pytest.fixture(scope="session")
def colour_session(tmp_path_factory) -> Path:
    """The same session with coloured spheres on the landmarks. Never modified."""
    return _render(tmp_path_factory, "colour", markers="colour", processes=2, **CLI_SESSION)


@pytest.fixture(scope="session")
def spheres_session(tmp_path_factory) -> Path:
    """Identical white spheres on every marker (tests.data.SPHERES_SESSION). Never modified."""
    return _render(tmp_path_factory, "spheres", processes=2, colours=1, **SPHERES_SESSION)


@pytest.fixture(scope="session")
def spheres3_session(tmp_path_factory) -> Path:
    """The same in three colour groups (left, right, the pelvis plate). Never modified."""
    return _render(tmp_path_factory, "spheres3", processes=2, colours=3, **SPHERES_SESSION)


@pytest.fixture(scope="session")
def rig_session(tmp_path_factory) -> Path:
    """The rig-calibration tests' session (tests.data.RIG_SESSION), PNG frames. Never modified."""
    return _render(tmp_path_factory, "rig", processes=1, **RIG_SESSION)


def _markerlab_run(src: Path, factory, name: str):
    """``markerlab run --quiet`` in a subprocess (as a user runs it) on a copy of `src`:
    (folder, returncode, stdout, stderr)."""
    from tests.capture.processes import markerlab

    folder = factory.mktemp(name) / "session"
    shutil.copytree(src, folder)
    return (folder, *markerlab("run", folder, "--quiet", timeout=900))


@pytest.fixture(scope="session")
def aruco_run(aruco_session, tmp_path_factory):
    """`markerlab run` on a copy of `aruco_session`: (folder, returncode, stdout, stderr). The
    whole system, run once for the command-line, batch and reliability tests. Never modified:
    copy the folder (with ``shutil.copytree``, which keeps the modification times, so its
    finished steps stay fresh)."""
    return _markerlab_run(aruco_session, tmp_path_factory, "aruco_run")


@pytest.fixture(scope="session")
def colour_run(colour_session, tmp_path_factory):
    """`markerlab run` on a copy of `colour_session`, as `aruco_run`. Never modified."""
    return _markerlab_run(colour_session, tmp_path_factory, "colour_run")


@pytest.fixture(scope="session")
def processed_session(aruco_run) -> Path:
    """The folder of `aruco_run`, which must have succeeded: the start of every fault of
    tests/capture/app/test_reliability.py. Never modified: copy it."""
    folder, code, _, err = aruco_run
    assert code == 0, err
    return folder


def pytest_configure(config):
    """Compile the numba kernels once, in the controller, before any pytest-xdist worker
    starts (:func:`capture.kernels.prepare_kernels`; a no-op when they are cached): otherwise,
    after an install, both workers and the first command-line runs compile them side by side."""
    if hasattr(config, "workerinput"):        # an xdist worker: its controller has done it
        return
    from capture.kernels import prepare_kernels

    prepare_kernels()


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items):
    """Mark ``slow`` every test that needs a rendered session; put each test in the
    pytest-xdist group of its file, and the tests of every file that uses a session fixture
    in one group (run with ``--dist loadgroup``, README.md), so that each worker builds its
    files' module fixtures once and each session fixture is rendered by one worker."""
    sharing = set()                         # the files with a test that uses a shared session
    for item in items:
        names = set(getattr(item, "fixturenames", ())) & set(RENDERED_SESSIONS)
        if names:
            item.add_marker(pytest.mark.slow)
        if names & set(SHARED_SESSIONS):
            sharing.add(item.path)
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            group = "sessions:" + ",".join(SHARED_SESSIONS) if item.path in sharing else item.path.as_posix()
            item.add_marker(pytest.mark.xdist_group(group))
