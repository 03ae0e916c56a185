"""Worker processes that cannot outlive the process that started them.

A :class:`WorkerPool` is a few fresh Python interpreters (``python -c ...``, not
``multiprocessing``) that run ``function(task)`` for the main process: each reads its tasks,
pickled, from a pipe on its standard input and sends back over a pipe on its standard output
the result, or the exception with its traceback, and the warnings the task raised (a worker's
own ``print`` goes to standard error). A fresh interpreter inherits no OpenCV or BLAS threads
and does not re-import the main script, so a script needs no ``if __name__ == "__main__":``
guard. No helper process (fork server, resource tracker) and no temporary file or folder is
involved.

:func:`run_pooled` runs tasks on a pool kept for the rest of the process (one per worker
count and initializer), so that workers stay warm between calls: trial detection
(:func:`capture.trial_detection.detect_trial`) starts each worker once, with OpenCV on one thread
and the compiled edge-fit kernel loaded.

The lifeline. The write end of a worker's task pipe is held by the main process alone: it is
not inheritable, every worker is started with only its own pipes, and a child forked from the
main process closes its copies (:func:`os.register_at_fork`). A thread of the worker reads
that pipe from the worker's first statements on, before any heavy import, and at end of file
it ends the worker at once (``os._exit``), in the middle of a task too. The operating system
closes the pipe when the main process ends, however it ends. What ends the workers:

- the main process exits, or calls :meth:`WorkerPool.close`: the pipes are closed, the workers
  read end-of-file and exit (any still running after :data:`CLOSE_TIMEOUT` is killed);
- Ctrl-C (SIGINT to the terminal's whole process group): workers ignore SIGINT from their
  first instant (the main process blocks SIGINT, SIGTERM and SIGHUP while it starts one, so a
  signal stays pending until the worker has set SIGINT to be ignored), so they print nothing;
  in the main process the ``KeyboardInterrupt`` kills the running pool's workers (SIGKILL,
  then waits for them) before it propagates;
- SIGTERM or SIGHUP to the main process: where the application turns them into an exception
  (the ``markerlab`` command line does), as Ctrl-C; otherwise their default action ends the
  main process, and then as SIGKILL;
- SIGKILL of the main process, or its crash: the kernel closes its pipes and every worker
  exits as soon as its lifeline thread runs (at once when idle; within the interpreter's
  thread switch interval in a task or an import);
- SIGTERM, SIGHUP or SIGKILL to the whole process group: workers take the default action (they
  end, silently), and the main process as above;
- a worker ends during a run (killed, out of memory): the main process raises
  :class:`WorkersStopped` naming its pid and exit status, and kills the others;
- a task raises: the main process raises the exception (its ``__cause__`` holds the worker's
  traceback); if other tasks were running, their workers are killed.

A pool whose workers were killed or ended is closed; :func:`run_pooled` replaces it at its next
call. Another user of worker processes (the session renderer, say) needs a module-level
function of one picklable task, an optional initializer, and :func:`report_progress` calls in
the task for a progress bar in the main process (``on_progress`` of :meth:`WorkerPool.run`).
"""

from __future__ import annotations

import atexit
import os
import pickle
import queue
import signal
import struct
import subprocess
import sys
import threading
import time
import traceback
import warnings
import weakref
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path

__all__ = ["WorkerPool", "WorkersStopped", "report_progress", "run_pooled"]

#: Seconds a worker is given to exit by itself after its task pipe is closed, before SIGKILL.
CLOSE_TIMEOUT = 2.0

#: Least seconds between two progress messages of a worker (:func:`report_progress`).
PROGRESS_INTERVAL = 0.2

# Messages: kind (1 byte), task id, payload length; then the payload.
_HEADER = struct.Struct("<cQQ")
_INIT, _TASK = b"I", b"T"                              # main -> worker
_DONE, _ERROR, _PROGRESS, _GONE = b"D", b"E", b"P", b"X"   # worker -> main (X: end of pipe)

#: Signals blocked in the main process while it starts a worker (the worker inherits the mask,
#: so these stay pending, not acted on, until it has set SIGINT to be ignored).
_START_BLOCKED = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))

# The worker's first statements: SIGINT ignored, the signals blocked at start unblocked, the
# lifeline started (in _serve) before any heavy import.
_BOOTSTRAP = ("# markerlab worker (capture.workers)\n"
              "import signal as s\n"
              "s.signal(s.SIGINT, s.SIG_IGN)\n"
              "if hasattr(s, 'pthread_sigmask'):\n"
              f"    s.pthread_sigmask(s.SIG_UNBLOCK, {[int(v) for v in _START_BLOCKED]!r})\n"
              "from capture.workers import _serve\n"
              "_serve()\n")


class WorkersStopped(Exception):
    """A worker process ended while it held a task (killed, out of memory, crashed); the
    pool's other workers have been killed.

    Attributes
    ----------
    pid : int
    returncode : int or None
        The worker's exit status (negative: the signal that ended it; None: unknown).
    """

    def __init__(self, pid: int, returncode: int | None):
        self.pid = pid
        self.returncode = returncode
        if returncode is None:
            how = "its exit status is unknown"
        elif returncode < 0:
            try:
                name = signal.Signals(-returncode).name
            except ValueError:
                name = f"signal {-returncode}"
            how = f"killed by {name}" + (", for example by the system running out of memory"
                                          if name == "SIGKILL" else "")
        else:
            how = f"exit code {returncode}"
        super().__init__(f"worker process {pid} stopped unexpectedly ({how})")


class _RemoteTraceback(Exception):
    """The traceback of an exception raised in a worker process (its ``__cause__``)."""

    def __init__(self, text: str):
        super().__init__(text)
        self.text = text

    def __str__(self) -> str:
        return f'\n"""\n{self.text}"""'


# --------------------------------------------------------------------------- main process side


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _read_exact(fd: int, n: int) -> bytes | None:
    """`n` bytes from `fd`, or None at end of file."""
    chunks, left = [], n
    while left:
        chunk = os.read(fd, min(left, 1 << 20))
        if not chunk:
            return None
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def _read_message(fd: int) -> tuple[bytes, int, bytes] | None:
    """One framed message (kind, task id, payload) from `fd`, or None at end of file."""
    head = _read_exact(fd, _HEADER.size)
    if head is None:
        return None
    kind, task_id, n = _HEADER.unpack(head)
    payload = _read_exact(fd, n) if n else b""
    return None if payload is None else (kind, task_id, payload)


class _Worker:
    """One worker process: its Popen, the write end of its task pipe (the lifeline) and the
    thread that reads its messages into the pool's queue."""

    def __init__(self, env: dict, messages: queue.SimpleQueue):
        task_r, self.task_w = os.pipe()
        result_r, result_w = os.pipe()
        try:
            blocked = hasattr(signal, "pthread_sigmask")
            if blocked:
                old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, _START_BLOCKED)
            try:
                self.proc = subprocess.Popen([sys.executable, "-c", _BOOTSTRAP], stdin=task_r,
                                             stdout=result_w, env=env, close_fds=True)
            finally:
                if blocked:
                    signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
        except BaseException:
            for fd in (self.task_w, result_r):
                os.close(fd)
            raise
        finally:
            os.close(task_r)
            os.close(result_w)
        self.pid = self.proc.pid
        self.reader = threading.Thread(target=self._read, args=(result_r, messages), daemon=True,
                                       name=f"worker-{self.pid}-results")
        self.reader.start()

    def _read(self, fd: int, messages: queue.SimpleQueue) -> None:
        try:
            while (message := _read_message(fd)) is not None:
                messages.put((self, *message))
        except OSError:
            pass
        finally:
            os.close(fd)
            messages.put((self, _GONE, 0, b""))

    def send(self, kind: bytes, task_id: int, payload: bytes) -> None:
        _write_all(self.task_w, _HEADER.pack(kind, task_id, len(payload)) + payload)

    def close_lifeline(self) -> None:
        if self.task_w >= 0:
            try:
                os.close(self.task_w)
            except OSError:
                pass
            self.task_w = -1

    def returncode(self, timeout: float) -> int | None:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None


def _worker_env() -> dict:
    """The environment of a worker: this one, with the folder holding this package first on
    PYTHONPATH (so ``capture`` imports even when it is not installed)."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


_LIVE_POOLS: weakref.WeakSet = weakref.WeakSet()

#: Where the warnings of tasks, raised again here, are recorded as shown (so that the warning
#: filters' "default" action shows each one once, as for the same code run in this process).
_WARNED: dict = {}


class WorkerPool:
    """`n_workers` worker processes that run ``function(task)`` for this process.

    Parameters
    ----------
    n_workers : int
        Number of worker processes (>= 1), all started at once.
    initializer : callable, optional
        A module-level function called without arguments in each worker when it starts (to
        import and warm up what the tasks use). If it raises, the first :meth:`run` raises
        the exception.

    Notes
    -----
    Functions and tasks travel pickled: a function is pickled by reference (module and name),
    so it must be importable by the worker (this process's ``sys.path`` is given to it). A
    pool runs one :meth:`run` at a time. Use it as a context manager, or call :meth:`close`;
    what ends each worker in every other case is in the module docstring.
    """

    def __init__(self, n_workers: int, initializer: Callable[[], object] | None = None):
        n_workers = int(n_workers)
        if n_workers < 1:
            raise ValueError(f"Expected `n_workers` >= 1, got {n_workers}.")
        self._messages: queue.SimpleQueue = queue.SimpleQueue()
        self._workers: list[_Worker] = []
        self._next_id = 1
        self._lock = threading.Lock()
        self._busy: dict[int, _Worker] = {}
        self._broken = False
        self.closed = False
        init = pickle.dumps((list(sys.path), initializer), pickle.HIGHEST_PROTOCOL)
        env = _worker_env()
        try:
            for _ in range(n_workers):
                worker = _Worker(env, self._messages)
                self._workers.append(worker)
                try:
                    worker.send(_INIT, 0, init)
                except BrokenPipeError:
                    raise WorkersStopped(worker.pid, worker.returncode(CLOSE_TIMEOUT)) from None
        except BaseException:
            self.close(kill=True)
            raise
        _LIVE_POOLS.add(self)

    @property
    def pids(self) -> list[int]:
        """Process ids of the workers."""
        return [w.pid for w in self._workers]

    @property
    def n_workers(self) -> int:
        return len(self._workers)

    def alive(self) -> bool:
        """Whether the pool is open and every worker is still running."""
        return not self.closed and all(w.proc.poll() is None for w in self._workers)

    def run(self, function: Callable, tasks: Iterable, on_result: Callable,
            on_progress: Callable[[int], object] | None = None) -> None:
        """Run ``function(task)`` for every task in the workers, calling ``on_result(result)``
        in this process as each task finishes (in the order they finish), and
        ``on_progress(n)`` when a task reports progress (:func:`report_progress`).

        Raises
        ------
        WorkersStopped
            A worker ended while it held a task; the pool is closed (its other workers killed).
        BaseException
            Whatever a task (or the initializer), `on_result` or `on_progress` raised, or an
            interruption (``KeyboardInterrupt``, a signal turned into an exception). If tasks
            were still running, the pool is closed and its workers killed first.
        """
        if not self._lock.acquire(blocking=False):
            raise RuntimeError("This WorkerPool is already running tasks (one run at a time).")
        try:
            self._run_locked(function, tasks, on_result, on_progress)
        finally:
            self._lock.release()

    def _run_locked(self, function, tasks, on_result, on_progress) -> None:
        if self.closed:
            raise RuntimeError("This WorkerPool is closed.")
        self._busy, self._broken = {}, False
        try:
            self._run(function, list(tasks), on_result, on_progress)
        except BaseException:
            if self._busy or self._broken:
                self.close(kill=True)
            raise

    def _run(self, function, tasks, on_result, on_progress) -> None:
        pending = deque(tasks)
        idle = list(self._workers)
        busy = self._busy
        while pending or busy:
            while pending and idle:
                worker, task = idle.pop(), pending.popleft()
                task_id = self._next_id
                self._next_id += 1
                payload = pickle.dumps((function, task), pickle.HIGHEST_PROTOCOL)
                busy[task_id] = worker
                try:
                    worker.send(_TASK, task_id, payload)
                except BrokenPipeError:
                    self._stopped(worker)
            worker, kind, task_id, payload = self._next_message()
            if kind == _PROGRESS:
                if on_progress is not None:
                    on_progress(int(payload))
                continue
            if kind == _GONE:
                self._stopped(worker)
            if task_id:
                del busy[task_id]
                idle.append(worker)
            else:                                        # the initializer's outcome
                self._broken = kind == _ERROR
            result, caught = pickle.loads(payload)
            for message, category, filename, lineno in caught:
                warnings.warn_explicit(message, category, filename, lineno, registry=_WARNED)
            if kind == _ERROR:
                exc, text = result
                exc.__cause__ = _RemoteTraceback(text)
                raise exc
            if task_id:
                on_result(result)

    def _next_message(self):
        # a timeout, so that Ctrl-C is acted on promptly on every platform
        while True:
            try:
                return self._messages.get(timeout=0.5)
            except queue.Empty:
                continue

    def _stopped(self, worker: _Worker) -> None:
        self._broken = True
        raise WorkersStopped(worker.pid, worker.returncode(CLOSE_TIMEOUT))

    def close(self, kill: bool = False) -> None:
        """Close the task pipes (idle workers exit); with `kill`, or for workers still running
        after :data:`CLOSE_TIMEOUT` seconds, SIGKILL. Returns when every worker has ended."""
        self.closed = True
        for w in self._workers:
            w.close_lifeline()
        if kill:
            for w in self._workers:
                _kill(w.proc)
        deadline = time.monotonic() + CLOSE_TIMEOUT
        for w in self._workers:
            if w.returncode(max(0.0, deadline - time.monotonic())) is None:
                _kill(w.proc)
                w.returncode(CLOSE_TIMEOUT)

    def _forget(self) -> None:
        """In a child forked from this process: close the copies of the lifelines (the workers
        belong to the parent) and let the pool go."""
        self.closed = True
        for w in self._workers:
            w.close_lifeline()
        self._workers = []

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(kill=exc_type is not None)


def _kill(proc: subprocess.Popen) -> None:
    try:
        proc.kill()
    except OSError:
        pass


# --------------------------------------------------------------------------- pools kept warm

_POOLS: dict[tuple, WorkerPool] = {}
_POOLS_LOCK = threading.Lock()


def run_pooled(n_workers: int, function: Callable, tasks: Iterable, on_result: Callable,
               on_progress: Callable[[int], object] | None = None,
               initializer: Callable[[], object] | None = None) -> None:
    """:meth:`WorkerPool.run` on the pool of `n_workers` workers started with `initializer`
    that is kept for the rest of the process (started at the first call; a pool that was
    closed or lost a worker is replaced), so that its workers stay warm between calls. If that
    pool is busy (a run in another thread), a pool of its own serves the call.
    """
    key = (n_workers, initializer)
    with _POOLS_LOCK:
        pool = _POOLS.get(key)
        if pool is not None and not pool._lock.acquire(blocking=False):
            pool = None                                 # busy in another thread
        elif pool is None or not pool.alive():
            if pool is not None:
                pool.close(kill=True)
                pool._lock.release()
            pool = _POOLS[key] = WorkerPool(n_workers, initializer)
            pool._lock.acquire()
    if pool is None:
        with WorkerPool(n_workers, initializer) as own:
            own.run(function, tasks, on_result, on_progress)
        return
    try:
        pool._run_locked(function, tasks, on_result, on_progress)
    finally:
        pool._lock.release()


@atexit.register
def _close_pools() -> None:
    for pool in list(_LIVE_POOLS):
        pool.close()
    _POOLS.clear()


def _after_fork_in_child() -> None:
    for pool in list(_LIVE_POOLS):
        pool._forget()
    _POOLS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


# --------------------------------------------------------------------------- worker side

_CURRENT: _Task | None = None      # the task a worker is running


class _Task:
    """The task running in this worker: where its progress goes."""

    def __init__(self, fd: int, task_id: int):
        self.fd, self.task_id = fd, task_id
        self.count, self.sent = 0, time.monotonic()

    def flush(self) -> None:
        if self.count:
            _send_message(self.fd, _PROGRESS, self.task_id, str(self.count).encode())
            self.count, self.sent = 0, time.monotonic()


def report_progress(n: int = 1) -> None:
    """In a task running in a worker process: `n` more units of it are done (the main process
    gets them, at most every :data:`PROGRESS_INTERVAL` seconds, through ``on_progress``).
    Anywhere else it does nothing."""
    task = _CURRENT
    if task is None:
        return
    task.count += int(n)
    if time.monotonic() - task.sent >= PROGRESS_INTERVAL:
        task.flush()


def _send_message(fd: int, kind: bytes, task_id: int, payload: bytes) -> None:
    _write_all(fd, _HEADER.pack(kind, task_id, len(payload)) + payload)


def _lifeline(fd: int, tasks: queue.SimpleQueue) -> None:
    """Read the messages of the main process; at end of file (the main process closed the
    pipe, or ended) end this process at once."""
    try:
        while (message := _read_message(fd)) is not None:
            tasks.put(message)
    except OSError:
        pass
    try:
        sys.stderr.flush()
    finally:
        os._exit(0)


def _outcome(function, arg) -> tuple[bytes, bytes]:
    """(kind, payload) of running ``function(arg)``: the result or the exception (with its
    traceback text), and the warnings raised, pickled."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result, kind = function(arg), _DONE
        except BaseException as exc:
            result, kind = (exc, traceback.format_exc()), _ERROR
    shown = [(w.message, w.category, w.filename, w.lineno) for w in caught]
    try:
        return kind, pickle.dumps((result, shown), pickle.HIGHEST_PROTOCOL)
    except Exception as exc:        # an unpicklable result, exception or warning
        if kind == _DONE:
            text = traceback.format_exc()
            result = (RuntimeError(f"The result of {function!r} cannot be sent back to the main "
                                   f"process: {exc}"), text)
        else:
            result = (RuntimeError(f"{type(result[0]).__name__}: {result[0]}"), result[1])
        shown = [(str(m), UserWarning, f, n) for m, _, f, n in shown]
        return _ERROR, pickle.dumps((result, shown), pickle.HIGHEST_PROTOCOL)


def _serve() -> None:
    """A worker's main loop (started by _BOOTSTRAP with SIGINT already ignored)."""
    global _CURRENT
    out = os.dup(1)                    # the result pipe; fd 1 (print) now goes to stderr
    os.dup2(2, 1)
    tasks: queue.SimpleQueue = queue.SimpleQueue()
    threading.Thread(target=_lifeline, args=(0, tasks), daemon=True, name="lifeline").start()
    try:
        while True:
            kind, task_id, payload = tasks.get()
            try:
                if kind == _INIT:
                    path, initializer = pickle.loads(payload)
                    sys.path[:] = path + [p for p in sys.path if p not in path]
                    if initializer is None:
                        continue
                    function, arg = _call, initializer
                else:
                    function, arg = pickle.loads(payload)
            except BaseException:
                function, arg = _reraise, sys.exc_info()[1]
            _CURRENT = _Task(out, task_id)
            result_kind, data = _outcome(function, arg)
            _CURRENT.flush()
            _CURRENT = None
            _send_message(out, result_kind, task_id, data)
            if kind == _INIT and result_kind == _ERROR:
                break
    except BrokenPipeError:            # the main process is gone
        pass
    sys.stderr.flush()
    os._exit(0)


def _reraise(exc: BaseException):
    raise exc


def _call(function: Callable[[], object]) -> None:
    function()
