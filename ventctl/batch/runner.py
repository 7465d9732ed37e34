"""Running batch tasks on dask.distributed and streaming their records to a JSON Lines file.

:func:`connect` gives a ``distributed.Client``: on an in-process :class:`distributed.LocalCluster`
of worker processes sized to the machine (the embedded default) or on an existing cluster
(``scheduler="tcp://host:8786"``). :func:`run` submits one Dask task per :class:`~ventctl.batch.items.Task`,
writes each task's records as soon as it completes, and skips items already in the file with
``resume``. A worker that dies mid-task is replaced, and its task is run again by the scheduler
(up to ``distributed.scheduler.allowed-failures`` times, then its items become error records): the
records are written only by this process, once per item.
"""

from __future__ import annotations

import logging
import os
import time
from contextlib import contextmanager
from dataclasses import dataclass

from ventctl.batch.items import Task, run_task
from ventctl.batch.output import RecordWriter, check_output, completed_keys
from ventctl.errors import VentctlError

#: how long to wait for an existing scheduler to answer, s
CONNECT_TIMEOUT_S = 10.0
#: log level of the embedded cluster's own loggers: what fails in a task comes back as an error record,
#: so dask's internal messages (e.g. a heartbeat that a loaded machine delays, logged at ERROR with a
#: traceback although the work goes on) stay out of the user's terminal
CLUSTER_LOG_LEVEL = logging.CRITICAL


class ClusterError(VentctlError):
    """A Dask scheduler that cannot be reached, or a bad cluster size."""


def default_workers() -> int:
    """Worker processes of the embedded cluster: one per CPU this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@contextmanager
def connect(scheduler: str | None = None, workers: int | None = None, memory_limit: str = "auto"):
    """A ``distributed.Client`` for the job, closed (and the embedded cluster shut down) on exit.

    Parameters
    ----------
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://127.0.0.1:8786``). Default: start a
        ``LocalCluster`` of ``workers`` single-threaded worker processes on 127.0.0.1 (its HTTP endpoint
        on a free port).
    workers : int, optional
        Worker processes of the embedded cluster (default :func:`default_workers`).
    memory_limit : str
        Memory limit of each embedded worker (Dask's ``memory_limit``).

    Raises
    ------
    ClusterError
        The scheduler does not answer within :data:`CONNECT_TIMEOUT_S`, or ``workers`` < 1.
    """
    from distributed import Client, LocalCluster

    if scheduler:
        if workers is not None:
            raise ClusterError("--workers sizes the embedded cluster: it cannot be combined with --scheduler")
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as e:
            raise ClusterError(f"scheduler {scheduler}: cannot connect ({type(e).__name__}: {e}); start one with "
                               f"'dask scheduler' and 'dask worker ADDRESS', or leave --scheduler out") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = default_workers() if workers is None else int(workers)
    if n < 1:
        raise ClusterError(f"--workers {n}: must be >= 1")
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=":0", memory_limit=memory_limit,
                      silence_logs=CLUSTER_LOG_LEVEL) as cluster, Client(cluster) as client:
        yield client


@dataclass
class RunStats:
    """What a run did.

    Attributes
    ----------
    items : int
        Items in the job (including skipped ones).
    skipped : int
        Items already in the output (``resume``).
    ok, errors : int
        Records written this run, by status.
    tasks : int
        Dask tasks submitted.
    workers : int
        Workers of the cluster when the job started.
    seconds : float
        Wall time from the first submission to the last record, s.
    """

    items: int
    skipped: int
    ok: int = 0
    errors: int = 0
    tasks: int = 0
    workers: int = 0
    seconds: float = 0.0

    @property
    def written(self) -> int:
        return self.ok + self.errors


def pending(tasks: list[Task], done: set[str]) -> list[Task]:
    """The tasks with their already-done items removed (a task of several items keeps the others)."""
    out = []
    for t in tasks:
        keep = [i for i, k in enumerate(t.keys) if k not in done]
        if len(keep) == len(t.keys):
            out.append(t)
        elif keep:
            out.append(t.narrow(keep))
    return out


def run(tasks: list[Task], out, client, *, kind: str, resume: bool = False, progress=None) -> RunStats:
    """Run ``tasks`` on ``client``'s cluster and append one record per item to ``out`` as they complete.

    Parameters
    ----------
    tasks : list of Task
    out : path
        The JSON Lines results file (checked before anything is submitted).
    client : distributed.Client
    kind : str
        Written into every record (``"diagnose"``, ``"fit"``, ``"sweep"``).
    resume : bool
        Skip items whose key is already in ``out`` (and append to it); without it ``out`` must not exist.
    progress : callable, optional
        ``progress(records, stats)`` after each task's records are written (for progress bars).

    Raises
    ------
    OutputError
        ``out`` cannot take the results.
    """
    from distributed import as_completed

    keys = [k for t in tasks for k in t.keys]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise VentctlError(f"item {dup} appears twice in the job: name each file once")
    path = check_output(out, resume)
    done = completed_keys(path) if resume else set()
    todo = pending(tasks, done)
    stats = RunStats(items=len(keys), skipped=sum(k in done for k in keys), tasks=len(todo),
                     workers=len(client.scheduler_info(n_workers=-1).get("workers", {})))
    t0 = time.perf_counter()
    with RecordWriter(path) as writer:
        if not todo:
            return stats
        futures = {client.submit(run_task, t, kind, pure=False, key=f"ventctl-{kind}-{i}-{os.getpid()}-{time.time_ns()}"): t
                   for i, t in enumerate(todo)}
        try:
            for fut in as_completed(futures):
                task = futures[fut]
                try:
                    records = fut.result()
                except Exception as e:  # the task's workers kept dying (KilledWorker) or it was lost
                    records = [{"key": k, "kind": kind, "status": "error", "source": s, "result": None,
                                "error": f"the task failed on the cluster ({type(e).__name__}: {e})", "seconds": None}
                               for k, s in zip(task.keys, task.sources or [{}] * len(task.keys))]
                for rec in records:
                    writer.write(rec)
                    if rec["status"] == "ok":
                        stats.ok += 1
                    else:
                        stats.errors += 1
                stats.seconds = time.perf_counter() - t0
                if progress is not None:
                    progress(records, stats)
        finally:
            client.cancel(list(futures))
    return stats
