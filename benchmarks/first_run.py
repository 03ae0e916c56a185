"""The first ``markerlab demo`` after an install against a second one: what compiling the kernels
costs a new user.

Each run is the console script in a fresh process on a fresh demo folder (so both render the
session and run the whole pipeline). The first starts with an empty numba cache (a new
``NUMBA_CACHE_DIR``: what a fresh install has, as deleting ``__pycache__/*.nbi|*.nbc`` does),
the second with the cache the first left. Reported: wall seconds of each run, their ratio, the
demo's own seconds per step (``--json``), whether the one-line compile notice was said, and the
machine's load average (the machine is shared).

    python -m benchmarks.first_run                # default demo, writes RESULTS_first_run.md
    python -m benchmarks.first_run --quick        # the --quick demo
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = Path(__file__).with_name("RESULTS_first_run.md")


def _commit() -> str:
    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    return out.stdout.strip() or "unknown"


def _demo(folder: Path, cache: Path, quick: bool) -> dict:
    """One ``markerlab demo FOLDER --json`` with numba's cache in `cache`: wall seconds, the
    demo's summary, and whether the compile notice was said."""
    from capture.kernels import NOTICE

    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    cmd = [sys.executable, "-m", "capture.app.cli", "demo", str(folder), "--json"] + (["--quick"] if quick else [])
    load = os.getloadavg()[0]
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    if proc.returncode != 0:
        raise SystemExit(f"demo failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    summary = json.loads((folder / "summary.json").read_text())
    return {"seconds": seconds, "cpu": cpu, "load": (load + os.getloadavg()[0]) / 2, "steps": summary["seconds_per_step"],
            "notice": NOTICE in proc.stderr, "rms_mm": summary["markers"]["rms_mm"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the --quick demo session")
    parser.add_argument("--no-write", action="store_true", help=f"do not rewrite {RESULTS.name}")
    args = parser.parse_args(argv)
    commit = _commit()
    with tempfile.TemporaryDirectory(prefix="markerlab_first_run_") as tmp:
        tmp = Path(tmp)
        cache = tmp / "numba_cache"
        cache.mkdir()
        first = _demo(tmp / "first", cache, args.quick)
        n_cached = len(list(cache.rglob("*.nbi")))
        second = _demo(tmp / "second", cache, args.quick)
    ratio = first["seconds"] / second["seconds"]
    steps = sorted(set(first["steps"]) | set(second["steps"]), key=list(first["steps"]).index)
    lines = [
        f"# first_run benchmark: markerlab demo{' --quick' if args.quick else ''}, commit {commit}, "
        f"{os.cpu_count()} cpus, load average {first['load']:.1f} / {second['load']:.1f}",
        "| run | numba cache | wall s | CPU s | " + " | ".join(f"{s} s" for s in steps)
        + " | compile notice | marker RMS mm |",
        "|---|---|---|---|" + "---|" * len(steps) + "---|---|",
    ]
    for name, run, cache_state in (("first", first, "empty"), ("second", second, f"{n_cached} kernels")):
        lines.append(f"| {name} | {cache_state} | {run['seconds']:.1f} | {run['cpu']:.1f} | "
                     + " | ".join(f"{run['steps'].get(s, float('nan')):.1f}" for s in steps)
                     + f" | {'yes' if run['notice'] else 'no'} | {run['rms_mm']:.3f} |")
    lines.append(f"first / second: wall {ratio:.2f}, CPU {first['cpu'] / second['cpu']:.2f}, "
                 f"track step {first['steps']['track'] / second['steps']['track']:.2f}")
    table = "\n".join(lines)
    print(table)
    if not args.no_write:
        RESULTS.write_text(_page(table, args.quick))
    return 0


def _page(table: str, quick: bool) -> str:
    return f"""## First demo after an install against a second one (capture.kernels)

Command (from the project root):

    python -m benchmarks.first_run{' --quick' if quick else ''}

Two `markerlab demo <fresh folder> --json` runs in fresh processes: the first with an empty numba
cache (`NUMBA_CACHE_DIR` a new folder, as on a fresh install), the second with the cache the first
left. Both render the session and run the whole pipeline; the steps are the demo's own
`seconds_per_step` (wall); CPU is the user + system time of the demo's whole process tree
(workers included), which a shared machine inflates less than wall time. Target: the first
within 1.3x of the second. The kernels are compiled once,
before the detection workers start, the triangulation kernels in the main process and the edge
kernel in a helper process at the same time (capture/kernels.py); the workers load them.

Before this (commit f302767, from the newcomer report of 2026-12-20): the first demo spent about
40 s more in "track static" (42.6 s against 1.5-7 s later), each detection worker compiling the
edge kernel and then the main process the triangulation kernels, with no notice.

```
{table}
```
"""


if __name__ == "__main__":
    sys.exit(main())
