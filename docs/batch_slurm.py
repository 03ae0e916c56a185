"""Process a study on a SLURM cluster with markerlab batch and dask-jobqueue (docs/batch.md).

Each SLURM job is one Dask worker process with one thread (detection is single-threaded per
chunk; the graph provides the parallelism); the cluster scales between 0 and ``--jobs`` jobs
while the batch runs. The driver (this script) runs on the login node or in a small job of its
own, and must see the sessions at the same paths as the compute nodes.

    pip install 'markerlab[batch]' dask-jobqueue
    python docs/batch_slurm.py /shared/study --jobs 100 --queue normal --account mylab

``--local`` runs the same code on a local cluster of ``--jobs`` processes instead (no SLURM,
no dask-jobqueue): the code path of the batch is the same, only the cluster object differs.
"""

from __future__ import annotations

import argparse
import sys


def make_cluster(args):
    """A dask-jobqueue SLURMCluster (or, with --local, a LocalCluster of the same shape)."""
    if args.local:
        from distributed import LocalCluster

        return LocalCluster(n_workers=args.jobs, threads_per_worker=1, processes=True)
    from dask_jobqueue import SLURMCluster

    cluster = SLURMCluster(
        queue=args.queue, account=args.account,
        cores=1, processes=1,             # one worker process, one thread, per job
        memory="4GB",                     # detection needs < 1 GB; model and report less
        walltime="04:00:00",              # a job may end: its tasks are run again by others
        job_extra_directives=["--cpus-per-task=1"],
        worker_extra_args=["--nthreads", "1"],
        job_script_prologue=[f"source {args.venv}/bin/activate"],
    )
    cluster.adapt(minimum_jobs=0, maximum_jobs=args.jobs)
    return cluster


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="+", help="session folders, folders of sessions, or lists of them")
    ap.add_argument("--jobs", type=int, default=10, help="most SLURM jobs (= Dask workers)")
    ap.add_argument("--queue", default=None, help="SLURM partition")
    ap.add_argument("--account", default=None, help="SLURM account")
    ap.add_argument("--venv", default=sys.prefix, help="the environment markerlab is installed in")
    ap.add_argument("--summary", default="batch_summary.json")
    ap.add_argument("--local", action="store_true", help="a local cluster instead of SLURM")
    args = ap.parse_args(argv)

    from distributed import Client

    from capture.app.batch import run_batch

    with make_cluster(args) as cluster, Client(cluster) as client:
        result = run_batch(args.sessions, client=client, summary=args.summary, say=print)
    print(f"{sum(s.ok for s in result.sessions)} of {len(result.sessions)} sessions ok in {result.seconds:.1f} s; "
          f"summary: {result.summary}")
    return 0 if result.ok else 1


if __name__ == "__main__":
    sys.exit(main())
