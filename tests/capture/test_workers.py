"""Worker pools (capture.workers): results, errors, warnings and progress come back; and workers
end with the main process however it ends (real processes, signals sent as a terminal sends
them)."""

import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
import warnings

import pytest

from capture.workers import WorkerPool, WorkersStopped, report_progress
from tests.capture.processes import Job, alive, linux_only, wait_until

#: Seconds within which a worker must be gone once the main process has ended or been killed.
GONE_WITHIN = 5.0


def _count(n: int) -> int:
    """A task: n units of work, each reported."""
    for _ in range(n):
        report_progress()
        time.sleep(0.002)
    return n


def _kill_own_worker(signum: int) -> None:
    os.kill(os.getpid(), signum)


def _unpicklable(_) -> object:
    return threading.Lock()


def _failing_initializer() -> None:
    raise RuntimeError("no camera driver in this worker")


def test_every_result_comes_back():
    with WorkerPool(2) as pool:
        results = []
        pool.run(math.factorial, range(40), results.append)
        assert sorted(results) == sorted(math.factorial(k) for k in range(40))
        assert len(set(pool.pids)) == 2 and os.getpid() not in pool.pids


def test_task_error_is_raised_here_with_the_worker_traceback():
    with WorkerPool(2) as pool:
        with pytest.raises(ValueError, match="math domain error") as info:
            pool.run(math.sqrt, [-1.0], lambda r: None)
        assert "ValueError: math domain error" in str(info.value.__cause__)
        assert pool.alive()                     # no other task was running: the pool is kept
        results = []
        pool.run(math.sqrt, [4.0, 9.0], results.append)
        assert sorted(results) == [2.0, 3.0]


def test_unpicklable_result_is_an_error_not_a_dead_worker():
    with WorkerPool(1) as pool, pytest.raises(RuntimeError, match="cannot be sent back"):
        pool.run(_unpicklable, [None], lambda r: None)


def test_warnings_of_a_task_reach_this_process():
    with WorkerPool(1) as pool, pytest.warns(UserWarning, match="camera 'cam_01': 3 frames dropped"):
        pool.run(warnings.warn, ["camera 'cam_01': 3 frames dropped"], lambda r: None)


def test_progress_of_every_unit_is_reported():
    seen = []
    with WorkerPool(2) as pool:
        pool.run(_count, [150, 70, 30], lambda r: None, seen.append)
    assert sum(seen) == 250                     # every unit, in batches at most every 0.2 s
    report_progress(5)                          # outside a worker: nothing happens


def test_initializer_error_is_raised_by_the_first_run():
    pool = WorkerPool(2, _failing_initializer)
    with pytest.raises(RuntimeError, match="no camera driver"):
        pool.run(abs, [-1], lambda r: None)
    assert pool.closed


@linux_only
def test_a_worker_killed_mid_task_stops_the_run():
    pool = WorkerPool(2)
    pids = pool.pids
    with pytest.raises(WorkersStopped, match=r"killed by SIGKILL") as info:
        pool.run(_kill_own_worker, [signal.SIGKILL], lambda r: None)
    assert info.value.pid in pids and info.value.returncode == -signal.SIGKILL
    assert pool.closed
    assert wait_until(lambda: not any(alive(p) for p in pids), GONE_WITHIN) is not None


# --------------------------------------------------------------------------- endings of the main process

#: A main process: a pool of 2 workers running tasks of 60 s; prints its workers' pids, then
#: waits for the tasks. Ctrl-C: one line "interrupted", exit 130.
MAIN = textwrap.dedent("""\
    import os, sys, time
    from capture.workers import WorkerPool
    try:
        pool = WorkerPool(2)
        extra = []
        {before}
        print(*pool.pids, *extra, flush=True)
        pool.run(time.sleep, [60, 60], print)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    """)


def _start_main(tmp_path, before: str = ""):
    """The MAIN script as a job; (job, worker pids, other pids printed)."""
    code = MAIN.format(before=textwrap.indent(before, "    ").strip())
    job = Job([sys.executable, "-c", code], tmp_path, stdout=subprocess.PIPE)
    line = job.proc.stdout.readline().split()
    assert line, job.stderr
    pids = [int(p) for p in line]
    return job, pids[:2], pids[2:]


@pytest.fixture
def main_job(tmp_path):
    job, workers, _ = _start_main(tmp_path)
    assert wait_until(lambda: all(alive(p) for p in workers), 10) is not None
    time.sleep(0.5)                             # the workers have taken their tasks
    yield job, workers
    job.close()


@linux_only
@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM])
def test_workers_end_with_a_killed_main_process(main_job, signum):
    job, workers = main_job
    os.kill(job.pid, signum)
    assert job.wait(30) == -signum
    assert job.left_over(GONE_WITHIN) == {}
    assert not any(alive(p) for p in workers)
    assert list(job.tmp.iterdir()) == []        # no temporary folder (pymp-*, sockets)


@linux_only
def test_ctrl_c_to_the_group_prints_only_the_main_process_line(main_job):
    job, workers = main_job
    os.killpg(job.pid, signal.SIGINT)
    assert job.wait(30) == 130
    assert job.stderr.splitlines() == ["interrupted"]      # no worker traceback
    assert job.left_over(GONE_WITHIN) == {}


#: A main process that counts SIGINTs instead of stopping, starts a pool when told (a line on
#: stdin) and runs short tasks.
COUNTING_MAIN = textwrap.dedent("""\
    import signal, sys
    from capture.workers import WorkerPool
    count = []
    signal.signal(signal.SIGINT, lambda *a: count.append(1))
    print("ready", flush=True)
    sys.stdin.readline()
    with WorkerPool(2) as pool:
        results = []
        pool.run(abs, range(-20, 0), results.append)
    print(sorted(results), len(count) > 0, flush=True)
    sys.stdin.readline()  # the storm has ended: finalisation restores SIGINT's default action
    """)


@linux_only
def test_workers_ignore_sigint_from_their_first_instant(tmp_path):
    """SIGINT to the group every 2 ms while the workers' interpreters start: they neither die nor
    print (the main process blocks SIGINT while it starts one; the worker ignores it first)."""
    job = Job([sys.executable, "-c", COUNTING_MAIN], tmp_path, stdout=subprocess.PIPE,
              stdin=subprocess.PIPE)
    storm = threading.Event()

    def send():
        while not storm.is_set() and job.proc.poll() is None:
            try:
                os.killpg(job.pid, signal.SIGINT)
            except ProcessLookupError:
                return
            time.sleep(0.002)

    try:
        assert job.proc.stdout.readline().strip() == b"ready", job.stderr
        sender = threading.Thread(target=send)
        sender.start()
        job.proc.stdin.write(b"go\n")
        job.proc.stdin.flush()
        out = job.proc.stdout.readline().decode()
        storm.set()
        sender.join()
        job.proc.stdin.write(b"bye\n")
        job.proc.stdin.flush()
        assert job.wait(60) == 0, job.stderr
        assert out.split(" True")[0] == str(list(range(1, 21))) and out.strip().endswith("True"), out
        assert job.stderr == ""
    finally:
        storm.set()
        job.close()


@linux_only
def test_a_child_forked_from_the_main_process_does_not_keep_the_workers(tmp_path):
    """A child forked (without exec) from the main process drops its copy of the lifelines: the
    workers end with the main process while that child lives on."""
    fork = "child = os.fork()\nif child == 0:\n    time.sleep(60)\n    os._exit(0)\nextra = [child]"
    job, workers, (child,) = _start_main(tmp_path, before=fork)
    try:
        assert wait_until(lambda: all(alive(p) for p in workers), 10) is not None
        os.kill(job.pid, signal.SIGKILL)
        job.wait(30)
        assert wait_until(lambda: not any(alive(p) for p in workers), GONE_WITHIN) is not None
        assert alive(child)
    finally:
        job.close()
