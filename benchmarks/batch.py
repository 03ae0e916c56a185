"""markerlab batch against markerlab run: many small sessions, serial runs against a Dask graph.

One run measures, on copies of the same rendered sessions (each variant on fresh copies):

* serial: ``markerlab run`` on each session one after the other (a process each, as a lab would
  script it; detection uses the cores as usual);
* ``markerlab batch`` (:func:`capture.app.batch.run_batch`) on a local cluster of 1 and of 2
  worker processes, the cluster's start included;
* the peak memory of each worker (its maximum resident set), with the same 2-worker cluster on
  2 sessions and on all of them: it must stay flat in the number of sessions;
* the scheduler's overhead per task: 2,000 empty tasks on the same cluster, and the batch's
  worker time not spent inside a task, per task;
* the cost of one detection chunk (the graph's unit of work), from the task records.

Wall times on a shared machine move with the other jobs (a virtual machine's cores also slow
down and speed up with its neighbours), so the three variants run in rounds (``--rounds``, in a
rotated order each round), every variant on fresh copies each time; the table holds each
variant's best wall time and the speed-ups between those, and the speed-up of each round is
printed too. The CPU time of the processes doing the work (the serial runs' child processes,
the workers) is printed beside the wall times, and the load average before and after.

    python -m benchmarks.batch [--sessions 6] [--rounds 3] [--work /tmp/markerlab-bench-batch]
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

#: The rendered session (the command-line tests' session, tests.data.CLI_SESSION): 4 cameras at
#: 1280 x 720, a 3-frame static trial, 30 walking frames, 40 calibration frames.
SESSION = {"cameras": 4, "size": (1280, 720), "frames": 30, "static_frames": 3, "calibration_frames": 40,
           "seed": 1}


LABEL = {"serial": "serial markerlab run", "b1": "markerlab batch, 1 worker",
         "b2": "markerlab batch, 2 workers"}


def render(work: Path) -> Path:
    """The rendered session, made once in `work` and reused by later runs."""
    from synthetic_images.session import make_session

    src = work / "rendered"
    if not (src / "session.toml").is_file():
        make_session(src, processes=2, overwrite=True, **SESSION)
    return src


def copies(src: Path, folder: Path, n: int) -> list[Path]:
    """`n` fresh copies of the session (no output/)."""
    shutil.rmtree(folder, ignore_errors=True)
    out = []
    for k in range(n):
        dst = folder / f"s{k:02d}"
        shutil.copytree(src, dst, ignore=shutil.ignore_patterns("output"))
        out.append(dst)
    return out


def serial(sessions: list[Path]) -> dict:
    t0, c0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    for s in sessions:
        subprocess.run([sys.executable, "-m", "capture.app.cli", "run", str(s), "-q"], check=True)
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return {"wall": time.perf_counter() - t0, "cpu": (c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime)}


def _worker_stats():
    import resource as r

    u = r.getrusage(r.RUSAGE_SELF)
    return {"maxrss_mb": u.ru_maxrss / 1024, "cpu": u.ru_utime + u.ru_stime}


def _noop(x):
    return x


def batch(sessions: list[Path], workers: int, *, overhead: bool = False) -> dict:
    """run_batch on a fresh local cluster of `workers` processes (its start timed too)."""
    from distributed import Client, LocalCluster

    from capture.app.batch import run_batch

    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=50)
    client = Client(cluster)
    try:
        start = time.perf_counter() - t0
        result = run_batch(sessions, client=client, progress=False, say=lambda line: None)
        wall = time.perf_counter() - t0
        stats = client.run(_worker_stats)
        out = {"wall": wall, "start": start, "result": result, "workers": stats,
               "cpu": sum(s["cpu"] for s in stats.values())}
        if overhead:
            n = 2000
            t = time.perf_counter()
            client.gather(client.map(_noop, range(n), pure=False))
            out["noop_ms"] = 1000 * (time.perf_counter() - t) / n
        return out
    finally:
        client.close()
        cluster.close()


def chunk_cost(result) -> dict:
    recs = [r for s in result.sessions for r in s.records.values()
            if r.step == "detect" and not r.info.get("up_to_date")]
    secs = [r.info["detect_seconds"] for r in recs]
    cpu = [r.info.get("detect_cpu_seconds", float("nan")) for r in recs]
    frames = [r.info["frames"] for r in recs]
    work = sum(r.seconds for s in result.sessions for r in s.records.values())
    return {"chunks": len(recs), "median_s": statistics.median(secs), "median_cpu_s": statistics.median(cpu),
            "frames": statistics.median(frames), "per_frame_ms": 1000 * sum(secs) / max(sum(frames), 1),
            "per_frame_cpu_ms": 1000 * sum(cpu) / max(sum(frames), 1), "task_seconds": work}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--work", type=Path, default=Path("/tmp/markerlab-bench-batch"))
    args = ap.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    t = time.perf_counter()
    src = render(args.work)
    print(f"rendered session: {src} ({time.perf_counter() - t:.1f} s)", flush=True)
    n = args.sessions

    runs = {"serial": [], "b1": [], "b2": []}
    order = list(runs)
    for k in range(args.rounds):
        for name in order[k % 3:] + order[:k % 3]:
            folder = args.work / name
            if name == "serial":
                r = serial(copies(src, folder, n))
            else:
                r = batch(copies(src, folder, n), 1 if name == "b1" else 2, overhead=(name == "b2"))
                bad = [s for s in r["result"].sessions if not s.ok]
                if bad:
                    print(f"FAILED: {bad[0].path}: {bad[0].error}")
                    return 1
            runs[name].append(r)
            start = f" (cluster start {r['start']:.1f} s)" if "start" in r else ""
            print(f"round {k + 1}, {LABEL[name]}: {r['wall']:.1f} s wall{start}, {r['cpu']:.1f} s CPU", flush=True)
        ser_k, b1_k, b2_k = (runs[name][-1]["wall"] for name in order)
        print(f"round {k + 1}: 2 workers {ser_k / b2_k:.2f}x serial, {b1_k / b2_k:.2f}x 1 worker", flush=True)
    ser, b1, b2 = (min(runs[name], key=lambda r: r["wall"]) for name in order)
    small = batch(copies(src, args.work / "batch2_small", 2), 2)
    bad = [s for s in small["result"].sessions if not s.ok]
    if bad:
        print(f"FAILED: {bad[0].path}: {bad[0].error}")
        return 1
    cost = chunk_cost(b2["result"])
    tasks = b2["result"].tasks
    idle = (2 * (b2["wall"] - b2["start"]) - cost["task_seconds"]) / tasks
    rss = lambda r: ", ".join(f"{w['maxrss_mb']:.0f}" for w in r["workers"].values())  # noqa: E731
    load1 = os.getloadavg()
    print()
    print("| | wall (s) | CPU (s) | speed-up (wall) |")
    print("|---|---|---|---|")
    print(f"| serial `markerlab run` x {n} | {ser['wall']:.1f} | {ser['cpu']:.1f} | 1.00 |")
    print(f"| `markerlab batch`, 1 worker | {b1['wall']:.1f} | {b1['cpu']:.1f} | {ser['wall'] / b1['wall']:.2f} |")
    print(f"| `markerlab batch`, 2 workers | {b2['wall']:.1f} | {b2['cpu']:.1f} | {ser['wall'] / b2['wall']:.2f} |")
    print()
    print(f"best of {args.rounds} rounds each. 2 workers over 1: {b1['wall'] / b2['wall']:.2f}x; tasks: {tasks} ({tasks // n} per session)")
    print(f"peak memory per worker (MB): 2 workers, {n} sessions: {rss(b2)}; 2 sessions: {rss(small)}; "
          f"1 worker, {n} sessions: {rss(b1)}")
    print(f"scheduler overhead: {b2['noop_ms']:.2f} ms per empty task; batch worker time outside tasks "
          f"(start-up, waiting on dependencies, scheduling): {idle:.2f} s per task")
    print(f"detection chunk: {cost['chunks']} chunks, median {cost['median_s']:.2f} s wall, "
          f"{cost['median_cpu_s']:.2f} s CPU for {cost['frames']:.0f} frames of one 1280x720 camera "
          f"({cost['per_frame_ms']:.1f} ms wall, {cost['per_frame_cpu_ms']:.1f} ms CPU per frame)")
    steps = {}
    for s in b2["result"].sessions:
        for k, v in s.step_seconds.items():
            steps[k] = steps.get(k, 0.0) + v / n
    print("work per session by step (s, 2 workers): " + ", ".join(f"{k} {v:.1f}" for k, v in steps.items()))
    print(f"load average before {load0[0]:.1f}, after {load1[0]:.1f}; cores {os.cpu_count()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
