"""Where a batch's tasks run: worker processes on this machine, or a Ray cluster.

An engine takes :class:`~rf_annotate_core.batch.plan.BatchItem` s one at a time
(:meth:`Engine.submit`) and hands back each one's :class:`~rf_annotate_core.batch.task.Outcome`
as it finishes (:meth:`Engine.wait`). A worker that dies mid-task (killed, out of memory)
gives a retryable failed outcome for the recording it held, and only for that one; the
scheduler in :mod:`rf_annotate_core.batch.runner` decides on retries.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import signal
import socket
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from multiprocessing.connection import wait as wait_any
from pathlib import Path
from typing import Any, Protocol

from rf_annotate_core.batch.plan import BatchItem
from rf_annotate_core.batch.task import Outcome, annotate_recording, worker_name
from rf_annotate_core.errors import ConfigError, WorkerError

log = logging.getLogger(__name__)

GIB = 1 << 30


@dataclass(frozen=True)
class TaskSpec:
    """What every task of one batch shares.

    Attributes:
        config: :class:`~rf_annotate_core.pipeline.PipelineConfig`.
        options: :class:`~rf_annotate_core.annotate.AnnotateOptions` (no progress bar).
        force: Redo complete outputs.
        score: Score outputs of recordings that carry ground truth.
    """

    config: Any = None
    options: Any = None
    force: bool = False
    score: bool = True

    def run(self, item: BatchItem) -> Outcome:
        """Annotate one recording as this batch does."""
        return annotate_recording(item.bag, item.out, self.config, self.options,
                                  force=self.force, score=self.score)


@dataclass(frozen=True)
class TaskResources:
    """What one task declares to the scheduler.

    Attributes:
        cpus: Cores (Ray's ``num_cpus``).
        memory_bytes: Memory (Ray's ``memory``; a scheduling figure, not a limit).
        gpus: GPUs (Ray's ``num_gpus``; 1 for ``--segmenter onnx`` on CUDA).
    """

    cpus: float = 1.0
    memory_bytes: int = GIB
    gpus: float = 0.0

    def __post_init__(self) -> None:
        if self.cpus <= 0 or self.memory_bytes < 0 or self.gpus < 0:
            msg = (f'task resources: cpus must be > 0, memory and gpus >= 0 (got cpus '
                   f'{self.cpus}, memory {self.memory_bytes} bytes, gpus {self.gpus})')
            raise ConfigError(msg)


class Engine(Protocol):
    """What the batch scheduler needs of an engine."""

    name: str

    def capacity(self) -> int:
        """Tasks that can run at once."""
        ...

    def submit(self, item: BatchItem) -> None:
        """Start one recording (the scheduler keeps at most :meth:`capacity` running)."""
        ...

    def wait(self, timeout: float) -> list[tuple[BatchItem, Outcome]]:
        """Outcomes of tasks finished since the last call; waits up to ``timeout`` s for one."""
        ...

    def cancel(self, item: BatchItem, why: str) -> Outcome:
        """Stop ``item``'s running task (its worker is killed); its failed outcome."""
        ...

    def close(self) -> None:
        """Stop every task still running and release the workers."""
        ...


# --- local worker processes ------------------------------------------------------------------

def _serve(conn: Connection, spec: TaskSpec) -> None:
    """A local worker: annotate the recordings the driver sends until it sends None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver handles Ctrl-C
    while True:
        try:
            item = conn.recv()
        except (EOFError, OSError):
            return
        if item is None:
            return
        conn.send(spec.run(item))


def exit_reason(exitcode: int | None) -> str:
    """A worker process's end in words (``was killed by SIGKILL``, ``ended with exit code 1``)."""
    if exitcode is None:
        return 'ended'
    if exitcode < 0:
        try:
            return f'was killed by {signal.Signals(-exitcode).name}'
        except ValueError:
            return f'was killed by signal {-exitcode}'
    return f'ended with exit code {exitcode}'


@dataclass
class _Worker:
    process: Any
    conn: Connection
    item: BatchItem | None = None


@dataclass
class LocalEngine:
    """Up to ``jobs`` worker processes on this machine (started with ``spawn``, each one
    annotating one recording at a time, replaced when it dies)."""

    spec: TaskSpec
    jobs: int = 1
    name: str = 'local'
    _workers: list[_Worker] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.jobs < 1:
            msg = f'--jobs must be >= 1 (got {self.jobs})'
            raise ConfigError(msg)
        self._ctx = mp.get_context('spawn')

    def capacity(self) -> int:
        """``jobs``."""
        return self.jobs

    def _start(self) -> _Worker:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_serve, args=(child, self.spec), daemon=True,
                                 name='rf-annotate-batch-worker')
        try:
            proc.start()
        except OSError as err:
            msg = f'a batch worker process could not start ({err})'
            raise WorkerError(msg) from err
        child.close()
        worker = _Worker(proc, parent)
        self._workers.append(worker)
        return worker

    def submit(self, item: BatchItem) -> None:
        """Send ``item`` to an idle worker, starting one if fewer than ``jobs`` run."""
        for worker in [w for w in self._workers if w.item is None]:
            try:
                worker.conn.send(item)
            except OSError:  # it died while idle: replace it
                worker.process.join(timeout=1)
                self._drop(worker)
                continue
            worker.item = item
            return
        worker = self._start()
        worker.item = item
        worker.conn.send(item)

    def wait(self, timeout: float) -> list[tuple[BatchItem, Outcome]]:
        """Collect finished recordings; a dead worker's recording comes back failed."""
        busy = [w for w in self._workers if w.item is not None]
        if not busy:
            return []
        wait_any([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout)
        done: list[tuple[BatchItem, Outcome]] = []
        for w in busy:
            assert w.item is not None
            item = w.item
            outcome = self._collect(w, item)
            if outcome is not None:
                done.append((item, outcome))
        return done

    def _collect(self, w: _Worker, item: BatchItem) -> Outcome | None:
        try:
            if w.conn.poll():
                outcome: Outcome = w.conn.recv()
                w.item = None
                return outcome
        except (EOFError, OSError):
            pass
        if w.process.is_alive():
            return None
        w.process.join()
        reason = exit_reason(w.process.exitcode)
        log.warning('batch worker %s (%s) %s while annotating %s', w.process.pid,
                    w.process.name, reason, item.bag)
        self._drop(w)
        return Outcome.failure(item.bag, item.out, f'{item.bag}: its worker process '
                               f'{w.process.pid} {reason} while annotating it', retryable=True,
                               worker=worker_name(w.process.pid))

    def cancel(self, item: BatchItem, why: str) -> Outcome:
        """Kill the worker running ``item`` (a new one starts with the next task)."""
        for w in self._workers:
            if w.item == item:
                pid = w.process.pid
                w.process.kill()
                w.process.join()
                self._drop(w)
                return Outcome.failure(item.bag, item.out, f'{item.bag}: {why}; its worker '
                                       f'process {pid} was stopped', retryable=True,
                                       worker=worker_name(pid))
        return Outcome.failure(item.bag, item.out, f'{item.bag}: {why}', retryable=True)

    def _drop(self, w: _Worker) -> None:
        w.conn.close()
        self._workers.remove(w)

    def close(self) -> None:
        """Tell idle workers to stop; terminate busy ones."""
        for w in list(self._workers):
            try:
                if w.item is None:
                    w.conn.send(None)
                else:
                    w.process.terminate()
            except (OSError, ValueError):
                pass
        for w in list(self._workers):
            w.process.join(timeout=10)
            if w.process.is_alive():
                w.process.kill()
                w.process.join()
            self._drop(w)


# --- Ray -------------------------------------------------------------------------------------

RAY_EXTRA = "pip install 'rf-annotate-ros[fleet]'"
CANCEL_WAIT_S = 30.0
"""How long a cancelled Ray task may take to end before its recording is tried again."""


def import_ray() -> Any:
    """The ``ray`` module, or a ConfigError that says how to install it."""
    try:
        import ray
    except ImportError as err:
        msg = f'--engine ray needs Ray, which is not installed here ({RAY_EXTRA})'
        raise ConfigError(msg) from err
    return ray


def annotate_recording_task(bag: str, out: str, spec: TaskSpec) -> Outcome:
    """The Ray task of one recording (a module-level function, so that workers import it)."""
    return spec.run(BatchItem(Path(bag), Path(out)))


def ray_remote(resources: TaskResources | None = None) -> Any:
    """:func:`annotate_recording_task` as a Ray remote function declaring ``resources``
    (no retries by Ray: the scheduler retries), for a user's own Ray pipeline::

        task = ray_remote(TaskResources(cpus=1))
        outcome = ray.get(task.remote('bags/free', 'out/free', TaskSpec()))
    """
    ray = import_ray()
    r = resources or TaskResources()
    return ray.remote(annotate_recording_task).options(
        num_cpus=r.cpus, memory=r.memory_bytes or None, num_gpus=r.gpus or None, max_retries=0)


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Refuse a ``HOST:PORT`` cluster address that nothing answers on (Ray itself would retry
    for minutes); ``auto`` and ``ray://`` addresses are left to Ray.

    Raises:
        WorkerError: Nothing accepts a connection at the address.
    """
    host, sep, port = address.rpartition(':')
    if address == 'auto' or '://' in address or not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip('[]'), int(port)), timeout=timeout_s).close()
    except OSError as err:
        msg = (f'no Ray cluster at {address}: {err.strerror or err}; start one there with '
               '`ray start --head`, or leave out --address to start one for this batch')
        raise WorkerError(msg) from err


@dataclass
class RayEngine:
    """One Ray task per recording, on a running cluster (``address``: ``auto`` or
    ``HOST:PORT``) or on a local one started here (``address`` None; ``local_cpus`` cores,
    bound to 127.0.0.1 so that nothing listens beyond this machine)."""

    spec: TaskSpec
    resources: TaskResources = field(default_factory=TaskResources)
    address: str | None = None
    local_cpus: int | None = None
    temp_dir: str | None = None
    name: str = 'ray'

    def __post_init__(self) -> None:
        self._ray = import_ray()
        self._owns = False
        if not self._ray.is_initialized():
            self._init()
        self._remote = ray_remote(self.resources)
        self._spec_ref = self._ray.put(self.spec)
        self._pending: dict[Any, BatchItem] = {}
        if self.capacity() < 1:
            have = self._ray.cluster_resources()
            self.close()
            msg = (f'the Ray cluster cannot run one task: it has {have.get("CPU", 0):g} CPUs, '
                   f'{have.get("GPU", 0):g} GPUs and {have.get("memory", 0) / GIB:.1f} GiB; a '
                   f'task asks for {self.resources.cpus:g} CPUs, {self.resources.gpus:g} GPUs '
                   f'and {self.resources.memory_bytes / GIB:.1f} GiB')
            raise ConfigError(msg)

    def _init(self) -> None:
        os.environ.setdefault('RAY_USAGE_STATS_ENABLED', '0')  # nothing leaves the machine
        common: dict[str, Any] = {'include_dashboard': False, 'log_to_driver': False,
                                  'logging_level': logging.WARNING}
        if self.address:
            check_reachable(self.address)
        try:
            if self.address:
                self._ray.init(address=self.address, **common)
            else:
                self._ray.init(num_cpus=self.local_cpus, _node_ip_address='127.0.0.1',
                               _temp_dir=self.temp_dir, **common)
        except (ConnectionError, RuntimeError, ValueError) as err:
            text = str(err.args[0] if err.args else err).strip().strip("'").splitlines()
            where = (f'at {self.address}' if self.address not in (None, 'auto') else
                     'running (--address auto)' if self.address else 'could start here')
            hint = ('; start one with `ray start --head`, or leave out --address to start one '
                    'for this batch' if self.address else '')
            why = text[0].rstrip('.') if text else type(err).__name__
            msg = f'no Ray cluster {where}: {why}{hint}'
            raise WorkerError(msg) from err
        self._owns = True

    def describe(self) -> str:
        """The cluster's resources and how many tasks they hold at once, in one line."""
        have = self._ray.cluster_resources()
        r = self.resources
        return (f'Ray cluster: {have.get("CPU", 0):g} CPUs, {have.get("GPU", 0):g} GPUs, '
                f'{have.get("memory", 0) / GIB:.1f} GiB for tasks; each task asks for '
                f'{r.cpus:g} CPUs, {r.gpus:g} GPUs and {r.memory_bytes / GIB:.1f} GiB: '
                f'{self.capacity()} at once')

    def capacity(self) -> int:
        """Tasks the cluster's resources hold at once (re-read: clusters grow and shrink)."""
        have = self._ray.cluster_resources()
        r = self.resources
        fits = [have.get('CPU', 0.0) / r.cpus]
        if r.gpus:
            fits.append(have.get('GPU', 0.0) / r.gpus)
        if r.memory_bytes:
            fits.append(have.get('memory', 0.0) / r.memory_bytes)
        return max(0, math.floor(min(fits) + 1e-9))

    def submit(self, item: BatchItem) -> None:
        """Submit one task."""
        ref = self._remote.remote(str(item.bag), str(item.out), self._spec_ref)
        self._pending[ref] = item

    def wait(self, timeout: float) -> list[tuple[BatchItem, Outcome]]:
        """Collect finished tasks; a task whose worker died comes back failed."""
        if not self._pending:
            return []
        ready, _ = self._ray.wait(list(self._pending), num_returns=1, timeout=timeout)
        if ready:
            ready, _ = self._ray.wait(list(self._pending), num_returns=len(self._pending),
                                      timeout=0)
        done = []
        for ref in ready:
            item = self._pending.pop(ref)
            done.append((item, self._get(ref, item)))
        return done

    def _get(self, ref: Any, item: BatchItem) -> Outcome:
        try:
            outcome: Outcome = self._ray.get(ref)
        except self._ray.exceptions.RayError as err:
            first = (str(err).strip().splitlines() or [''])[0]
            log.warning('Ray task of %s failed: %s: %s', item.bag, type(err).__name__, first)
            return Outcome.failure(item.bag, item.out,
                                   f'{item.bag}: the Ray task failed ({type(err).__name__}: '
                                   f'{first})', retryable=True)
        return outcome

    def cancel(self, item: BatchItem, why: str) -> Outcome:
        """Cancel ``item``'s task (its worker is killed) and wait until it has ended, so
        that a retry does not meet it still writing."""
        refs = [ref for ref, it in self._pending.items() if it == item]
        for ref in refs:
            del self._pending[ref]
            try:
                self._ray.cancel(ref, force=True)
                self._ray.wait([ref], timeout=CANCEL_WAIT_S)
            except Exception as err:  # it ended meanwhile
                log.debug('cancel %s: %s', item.bag, err)
        return Outcome.failure(item.bag, item.out, f'{item.bag}: {why}; its Ray task was '
                               'cancelled', retryable=True)

    def close(self) -> None:
        """Cancel unfinished tasks; shut down a cluster this engine started."""
        for ref in list(self._pending):
            try:
                self._ray.cancel(ref, force=True)
            except Exception as err:  # a task that ended meanwhile cannot be cancelled
                log.debug('cancel: %s', err)
        self._pending.clear()
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
            self._owns = False
