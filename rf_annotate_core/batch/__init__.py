"""Batch annotation of many recordings: local worker processes or a Ray cluster, resumable.

A user's own pipeline calls one recording's annotation as a task::

    from rf_annotate_core.batch import annotate_recording
    outcome = annotate_recording('bags/free', 'out/free')      # never raises for a bad bag
    print(outcome.status, outcome.error or outcome.lines[0])

or, on Ray, :func:`~rf_annotate_core.batch.engines.ray_remote` with the resources to declare.
The whole batch (skip what is complete, retry crashes, ``batch.json``) is :func:`run_batch`.
"""

from rf_annotate_core.batch.engines import (
    Engine,
    LocalEngine,
    RayEngine,
    TaskResources,
    TaskSpec,
    annotate_recording_task,
    ray_remote,
)
from rf_annotate_core.batch.plan import BatchItem, expand_recordings, output_name, plan_batch
from rf_annotate_core.batch.runner import (
    JOURNAL,
    BatchReport,
    format_table,
    run_batch,
    write_journal,
)
from rf_annotate_core.batch.task import (
    DONE,
    FAILED,
    SKIPPED,
    Outcome,
    annotate_recording,
    clean_partials,
    output_is_complete,
    partials,
)

__all__ = ['DONE', 'FAILED', 'JOURNAL', 'SKIPPED', 'BatchItem', 'BatchReport', 'Engine',
           'LocalEngine', 'Outcome', 'RayEngine', 'TaskResources', 'TaskSpec',
           'annotate_recording', 'annotate_recording_task', 'clean_partials',
           'expand_recordings', 'format_table', 'output_is_complete', 'output_name',
           'partials', 'plan_batch', 'ray_remote', 'run_batch', 'write_journal']
