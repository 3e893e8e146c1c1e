"""The batch scheduler: skip what is done, run the rest on an engine, retry crashes, report.

Every recording ends in ``batch.json`` as ``done``, ``skipped`` or ``failed`` (with its error);
none is dropped. ``batch.json`` is rewritten (atomically) as each recording finishes, so a
batch stopped half-way says what it finished; a re-run skips those.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from rf_annotate_core.batch.engines import Engine
from rf_annotate_core.batch.plan import BatchItem
from rf_annotate_core.batch.task import (
    DONE,
    FAILED,
    SKIPPED,
    Outcome,
    clean_partials,
    output_is_complete,
    recorded_bag,
    skipped_outcome,
)
from rf_annotate_core.errors import ConfigError, OutputError

log = logging.getLogger(__name__)

JOURNAL = 'batch.json'
PENDING = 'pending'
POLL_S = 0.5


@dataclass
class BatchReport:
    """The outcome of every recording of a batch, in the order given."""

    items: list[BatchItem]
    outcomes: dict[BatchItem, Outcome] = field(default_factory=dict)
    earlier_errors: dict[BatchItem, list[str]] = field(default_factory=dict)
    engine: str = ''
    started: float = field(default_factory=time.time)
    seconds: float = 0.0
    interrupted: bool = False

    def count(self, status: str) -> int:
        """Recordings with this status."""
        return sum(1 for o in self.outcomes.values() if o.status == status)

    @property
    def failed(self) -> list[Outcome]:
        """The recordings that failed, in order."""
        return [self.outcomes[i] for i in self.items
                if i in self.outcomes and self.outcomes[i].status == FAILED]

    @property
    def ok(self) -> bool:
        """Every recording done or skipped."""
        return len(self.outcomes) == len(self.items) and not self.failed

    def to_json(self) -> dict[str, Any]:
        """The ``batch.json`` document."""
        rows = []
        for item in self.items:
            o = self.outcomes.get(item)
            row: dict[str, Any] = (o.to_json() if o else
                                   {'bag': str(item.bag), 'out': str(item.out),
                                    'status': PENDING})
            row['name'] = item.name
            if self.earlier_errors.get(item):
                row['earlier_errors'] = list(self.earlier_errors[item])
            rows.append(row)
        done = [o for o in self.outcomes.values() if o.status == DONE]
        return {
            'engine': self.engine,
            'started': time.strftime('%Y-%m-%dT%H:%M:%S%z', time.localtime(self.started)),
            'seconds': round(self.seconds, 3),
            'interrupted': self.interrupted,
            'totals': {'recordings': len(self.items), DONE: self.count(DONE),
                       SKIPPED: self.count(SKIPPED), FAILED: self.count(FAILED),
                       PENDING: len(self.items) - len(self.outcomes),
                       'frames': sum(o.frames for o in self.outcomes.values()),
                       'tags': sum(o.tags for o in self.outcomes.values()),
                       'matched': sum(o.matched for o in self.outcomes.values()),
                       'task_seconds': round(sum(o.seconds for o in done), 3)},
            'recordings': rows,
        }


def write_journal(path: Path, report: BatchReport) -> None:
    """Write ``batch.json`` whole (a temporary sibling renamed into place)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', dir=path.parent)
        with os.fdopen(fd, 'w', encoding='utf-8') as f:
            json.dump(report.to_json(), f, indent=1)
            f.write('\n')
        os.replace(tmp, path)
    except OSError as err:
        msg = f'{path} cannot be written ({err.strerror or err})'
        raise OutputError(msg) from err


def _previous_scores(journal: Path | None) -> dict[str, Any]:
    """Scores of a previous run's ``batch.json`` by output directory (for skipped ones)."""
    if journal is None or not journal.is_file():
        return {}
    try:
        doc = json.loads(journal.read_text(encoding='utf-8'))
        return {r['out']: r.get('scores') for r in doc.get('recordings', [])
                if r.get('scores') and r.get('status') in (DONE, SKIPPED)}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def _same(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False


def triage(item: BatchItem, force: bool, previous: dict[str, Any]) -> Outcome | None:
    """The outcome of a recording that need not run (complete output: skipped; an output
    path taken by something else: failed), or None to run it."""
    if not output_is_complete(item.out):
        if not item.out.exists():
            return None
        return Outcome.failure(item.bag, item.out,
                               f'{item.out} exists and is not an RF-Annotate output; move it '
                               'away or choose another --out-root', retryable=False)
    made_from = recorded_bag(item.out)
    if made_from is not None and not _same(made_from, item.bag):
        return Outcome.failure(item.bag, item.out,
                               f'{item.out} holds the output of another recording, '
                               f'{made_from}; choose another --out-root', retryable=False)
    if force:
        return None
    return replace(skipped_outcome(item.bag, item.out), scores=previous.get(str(item.out)))


LOCK = '.batch.lock'
"""Held (``flock``) beside ``batch.json`` while a batch writes into its output root."""


@contextlib.contextmanager
def output_root_lock(root: Path) -> Iterator[None]:
    """Hold the output root for one batch at a time: a second batch into the same root would
    take the first one's half-written outputs for leftovers.

    Raises:
        OutputError: Another batch holds it (its process id is named).
    """
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK
    try:
        f = path.open('a+', encoding='utf-8')
    except OSError as err:
        msg = f'{root} cannot be written ({err.strerror or err})'
        raise OutputError(msg) from err
    try:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            f.seek(0)
            holder = f.read().strip() or 'another process'
            msg = (f'another batch ({holder}) is writing into {root}; wait for it or choose '
                   'another --out-root')
            raise OutputError(msg) from err
        f.seek(0)
        f.truncate()
        f.write(f'pid {os.getpid()} on {os.uname().nodename}\n')
        f.flush()
        try:
            yield
        finally:
            path.unlink(missing_ok=True)
    finally:
        f.close()


def run_batch(items: Sequence[BatchItem], engine: Engine, *, retries: int = 2,
              force: bool = False, progress: bool = True, journal: Path | None = None,
              on_outcome: Callable[[BatchItem, Outcome], None] | None = None,
              timeout_s: float = 0.0) -> BatchReport:
    """Annotate every item on ``engine``; complete outputs are skipped (``force``: redone).

    Args:
        items: The recordings and their outputs.
        engine: Where tasks run (:class:`~rf_annotate_core.batch.engines.LocalEngine`,
            :class:`~rf_annotate_core.batch.engines.RayEngine`); closed here.
        retries: Further attempts for a recording whose task crashed or whose worker died
            (a recording that cannot be read is reported at once).
        force: Redo recordings whose output is complete.
        progress: Show a progress bar (done, running, failed, ETA).
        journal: ``batch.json`` to write as recordings finish (None: none).
        on_outcome: Called with each recording's final outcome.
        timeout_s: Stop an attempt that runs longer (s; a stalled file system, a hung
            worker); it counts as a crash (retried). 0: no limit.

    Returns:
        Every recording's outcome; failures are in it, never raised.
    """
    if retries < 0 or timeout_s < 0:
        engine.close()
        msg = f'--retries and --timeout must be >= 0 (got {retries} and {timeout_s})'
        raise ConfigError(msg)
    limits = _Limits(retries, timeout_s)
    if journal is None:
        return _run(items, engine, limits, force, progress, None, on_outcome)
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(output_root_lock(journal.parent))
        except OutputError:
            engine.close()
            raise
        return _run(items, engine, limits, force, progress, journal, on_outcome)


@dataclass(frozen=True)
class _Limits:
    retries: int
    timeout_s: float


def _overdue(started: dict[BatchItem, float], timeout_s: float) -> list[BatchItem]:
    """The running items whose attempt has lasted longer than ``timeout_s`` (0: none)."""
    if timeout_s <= 0:
        return []
    now = time.monotonic()
    return [item for item, t in started.items() if now - t > timeout_s]


def _run(items: Sequence[BatchItem], engine: Engine, limits: _Limits, force: bool,
         progress: bool, journal: Path | None,
         on_outcome: Callable[[BatchItem, Outcome], None] | None) -> BatchReport:
    report = BatchReport(list(items), engine=engine.name)
    t0 = time.perf_counter()
    previous = _previous_scores(journal)
    todo: deque[BatchItem] = deque()
    for item in report.items:
        early = triage(item, force, previous)
        if early is None:
            todo.append(item)
        else:
            report.outcomes[item] = early
    bar = _Bar(len(report.items), len(report.outcomes), report, progress)

    def finish(item: BatchItem, outcome: Outcome) -> None:
        report.outcomes[item] = outcome
        report.seconds = time.perf_counter() - t0
        if journal is not None:
            write_journal(journal, report)
        if on_outcome is not None:
            on_outcome(item, outcome)
        bar.done(item, outcome)

    if journal is not None:
        write_journal(journal, report)
    attempts: dict[BatchItem, int] = {}
    running: dict[BatchItem, float] = {}  # item -> when its attempt started
    try:
        while todo or running:
            while todo and len(running) < max(1, engine.capacity()):
                item = todo.popleft()
                attempts[item] = attempts.get(item, 0) + 1
                running[item] = time.monotonic()
                engine.submit(item)
            bar.show(len(running))
            finished = engine.wait(POLL_S)
            finished += [(item, engine.cancel(item, f'took longer than --timeout '
                                                    f'{limits.timeout_s:g} s'))
                         for item in _overdue(running, limits.timeout_s)
                         if item not in {i for i, _ in finished}]
            for item, outcome in finished:
                running.pop(item, None)
                outcome = replace(outcome, attempts=attempts[item])
                if (outcome.status == FAILED and outcome.retryable
                        and attempts[item] <= limits.retries):
                    report.earlier_errors.setdefault(item, []).append(outcome.error)
                    log.warning('%s (attempt %d of %d); trying again', outcome.error,
                                attempts[item], limits.retries + 1)
                    clean_partials(item.out)
                    todo.appendleft(item)
                    continue
                if outcome.status == FAILED:
                    clean_partials(item.out)
                finish(item, outcome)
    except KeyboardInterrupt:
        report.interrupted = True
        raise
    finally:
        engine.close()
        for item in running:
            clean_partials(item.out)
        report.seconds = time.perf_counter() - t0
        bar.close()
        if journal is not None:
            write_journal(journal, report)
    return report


class _Bar:
    """The progress bar over recordings: done (skipped ones included), running, failed, ETA;
    redrawn when a count changes, and once a second on a terminal."""

    def __init__(self, total: int, initial: int, report: BatchReport, enabled: bool) -> None:
        from tqdm import tqdm

        self._report = report
        self._bar = tqdm(total=total, initial=initial, desc='recordings', unit='rec',
                         disable=not enabled, dynamic_ncols=True)
        self._tty = enabled and sys.stderr.isatty()
        self._shown = ('', 0.0)

    def show(self, running: int) -> None:
        r = self._report
        text = f'running {running}, failed {r.count(FAILED)}, skipped {r.count(SKIPPED)}'
        now = time.monotonic()
        if text != self._shown[0] or (self._tty and now - self._shown[1] >= 1.0):
            self._bar.set_postfix_str(text)
            self._shown = (text, now)

    def done(self, item: BatchItem, outcome: Outcome) -> None:
        if outcome.status == FAILED:
            self._bar.write(f'ERROR: {outcome.error}', file=sys.stderr)
        self._bar.update(1)

    def close(self) -> None:
        self._bar.close()


# --- the closing table ---------------------------------------------------------------------

def _score(o: Outcome, key: str) -> str:
    v = (o.scores or {}).get(key)
    return '-' if v is None else f'{v:.2f}'


def format_table(report: BatchReport) -> str:
    """Per recording: status, frames, tracks, tags matched, seconds, attempts and the scores
    where the recording carries ground truth; then the totals."""
    head = (f'{"recording":<24} {"status":<8} {"frames":>6} {"tracks":>6} {"tags":>7} '
            f'{"s":>7} {"tries":>5} {"IR":>5} {"MP":>5} {"maskF":>5}')
    lines = [head, '-' * len(head)]
    for item in report.items:
        o = report.outcomes.get(item)
        if o is None:
            lines.append(f'{item.name:<24} {PENDING:<8}')
            continue
        lines.append(f'{item.name[:24]:<24} {o.status:<8} {o.frames:>6} {o.tracks:>6} '
                     f'{f"{o.matched}/{o.tags}":>7} {o.seconds:>7.1f} {o.attempts:>5} '
                     f'{_score(o, "instance_recall"):>5} {_score(o, "matching_precision"):>5} '
                     f'{_score(o, "mask_f"):>5}')
    lines.append('-' * len(head))
    t = report.to_json()['totals']
    rate = (t[DONE] * 3600 / report.seconds) if report.seconds > 0 and t[DONE] else 0.0
    plural = 's' if t['recordings'] != 1 else ''
    lines.append(f'{t["recordings"]} recording{plural}: {t[DONE]} done, {t[SKIPPED]} skipped, '
                 f'{t[FAILED]} failed' + (f', {t[PENDING]} not finished' if t[PENDING] else '')
                 + f'; {t["frames"]} frames, {t["matched"]}/{t["tags"]} tags matched; '
                 f'{report.seconds:.1f} s on {report.engine} ({rate:.0f} recordings/h)')
    for o in report.failed:
        lines.append(f'  failed: {o.error}')
    return '\n'.join(lines)
