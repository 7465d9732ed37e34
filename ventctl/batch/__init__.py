"""Batch diagnosis and design sweeps on dask.distributed.

- :func:`diagnosis_tasks` (``ventctl batch diagnose``): one task per recording file, one per group
  of breaths of one (R, C) setting of a Kaggle file (read from its byte ranges only);
- :func:`sweep_tasks` (``ventctl sweep``): a grid or random population of design points (lung
  parameters, plant mismatches, PIP levels, controller settings), a few points per task, each
  evaluated with :func:`ventctl.evaluate.evaluate`;
- :func:`connect` and :func:`run`: an embedded ``LocalCluster`` or an existing scheduler, results
  streamed to a JSON Lines file as tasks complete, ``resume`` skipping items already there.

Library code: nothing here prints; ``run`` reports progress through a callback.
"""

from ventctl.batch.items import ANALYSES, KAGGLE_BREATHS_PER_ITEM, Task, diagnose_replay, diagnosis_tasks, run_task
from ventctl.batch.output import OutputError, completed_keys, read_records
from ventctl.batch.runner import ClusterError, RunStats, connect, default_workers, run
from ventctl.batch.sweep import load_over, sweep_tasks

__all__ = ["ANALYSES", "KAGGLE_BREATHS_PER_ITEM", "Task", "diagnose_replay", "diagnosis_tasks", "run_task",
           "OutputError", "completed_keys", "read_records", "ClusterError", "RunStats", "connect",
           "default_workers", "run", "load_over", "sweep_tasks"]
