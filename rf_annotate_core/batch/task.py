"""One recording's annotation as a task: the unit a batch schedules, retries and reports.

:func:`annotate_recording` never raises for a recording that cannot be annotated; it returns an
:class:`Outcome` saying so, so that a scheduler (the local pool, Ray, a user's own pipeline)
can tell a bad recording (reported at once) from a crash (worth another attempt). Its output
directory appears whole or not at all, as with ``rf-annotate annotate``.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from rf_annotate_core.errors import OutputError, RFAnnotateError
from rf_annotate_core.evaluation import ANNOTATIONS, ASSIGNMENTS

DONE = 'done'
SKIPPED = 'skipped'
FAILED = 'failed'

PARTIAL_MARKS = ('.partial-', '.redo-', '.old-')
"""What a hidden sibling of an output directory carries in its name while it is being built
(``.NAME.partial-*``, by :class:`~rf_annotate_core.output.OutputDirectory`) or swapped in for
``--force`` (``.NAME.redo-*``, ``.NAME.old-*``)."""


@dataclass(frozen=True)
class Outcome:
    """What became of one recording.

    Attributes:
        bag: The recording.
        out: Its output directory.
        status: ``done``, ``skipped`` (its output was complete) or ``failed``.
        error: Why it failed (one line), else empty.
        retryable: A failure that another attempt may not repeat (a crash, a worker that
            died, a file system error); a recording that cannot be read is not.
        frames: Frames annotated.
        tracks: Registered tracks.
        tags: Tags read.
        matched: Tags matched to a track.
        seconds: Time inside the task (reading, annotating, writing, scoring).
        recording_s: Length of the recording.
        scores: Instance recall, matching precision, mask and boundary F when the recording
            carries ground truth (``BAG/ground_truth``), else None.
        note: Why a recording with ground truth has no scores (its output stands).
        lines: The summary ``rf-annotate annotate`` prints for it.
        attempts: Attempts made (set by the scheduler).
        worker: Where it ran (``host:pid``).
        peak_rss_mb: The worker process's peak resident memory when the task ended (MiB; a
            worker that ran several tasks reports the largest so far): what to declare with
            ``--memory-per-task``.
    """

    bag: str
    out: str
    status: str
    error: str = ''
    retryable: bool = False
    frames: int = 0
    tracks: int = 0
    tags: int = 0
    matched: int = 0
    seconds: float = 0.0
    recording_s: float = 0.0
    scores: dict[str, float | None] | None = None
    note: str = ''
    lines: tuple[str, ...] = ()
    attempts: int = 1
    worker: str = ''
    peak_rss_mb: float = 0.0

    def to_json(self) -> dict[str, Any]:
        """JSON-ready form (``batch.json``)."""
        d = asdict(self)
        d['lines'] = list(self.lines)
        d['seconds'] = round(self.seconds, 3)
        d['recording_s'] = round(self.recording_s, 3)
        d['peak_rss_mb'] = round(self.peak_rss_mb, 1)
        return d

    @classmethod
    def failure(cls, bag: str | Path, out: str | Path, error: str, *, retryable: bool,
                seconds: float = 0.0, worker: str = '') -> Outcome:
        """A failed outcome (``worker``: where it ran; default this process)."""
        return cls(str(bag), str(out), FAILED, error=error, retryable=retryable,
                   seconds=seconds, worker=worker or worker_name())


def worker_name(pid: int | None = None) -> str:
    """``host:pid`` of a worker process (default: this one), as ``Outcome.worker`` gives it."""
    return f'{os.uname().nodename}:{os.getpid() if pid is None else pid}'


def peak_rss_mb() -> float:
    """This process's peak resident memory (MiB; 0 where the platform does not say)."""
    try:
        import resource
    except ImportError:  # not POSIX
        return 0.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def output_is_complete(out: str | Path) -> bool:
    """Whether ``out`` holds a finished output directory (it is renamed into place only when
    whole, so one with both JSON files is complete)."""
    out = Path(out)
    return (out / ANNOTATIONS).is_file() and (out / ASSIGNMENTS).is_file()


def _assignments(out: str | Path) -> dict[str, Any]:
    """An output directory's ``assignments.json`` ({} where it cannot be read)."""
    try:
        doc = json.loads((Path(out) / ASSIGNMENTS).read_text(encoding='utf-8'))
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}


def recorded_bag(out: str | Path) -> Path | None:
    """The recording a finished output directory was made from (its ``assignments.json``)."""
    bag = _assignments(out).get('bag')
    return Path(bag) if bag else None


def partials(out: str | Path) -> list[Path]:
    """The hidden siblings an interrupted attempt at ``out`` may have left behind."""
    out = Path(out)
    if not out.parent.is_dir():
        return []
    heads = (*(f'.{out.name}{mark}' for mark in PARTIAL_MARKS), f'..{out.name}.redo-')
    return sorted(p for p in out.parent.iterdir() if p.name.startswith(heads))


def clean_partials(out: str | Path) -> int:
    """Remove what an interrupted attempt at ``out`` left behind; returns how many."""
    found = partials(out)
    for p in found:
        shutil.rmtree(p, ignore_errors=True)
    return len(found)


def annotate_recording(bag: str | Path, out: str | Path, config: Any = None,
                       options: Any = None, *, force: bool = False,
                       score: bool = True) -> Outcome:
    """Annotate one recording into ``out``; the unit of a batch (picklable in and out).

    Args:
        bag: The recording.
        out: Its output directory; written whole or not at all.
        config: :class:`~rf_annotate_core.pipeline.PipelineConfig` (None: the defaults).
        options: :class:`~rf_annotate_core.annotate.AnnotateOptions` (None: the defaults
            without a progress bar).
        force: Redo a complete output (the old one is replaced only once the new one is
            whole); else a complete output is left as it is (``skipped``).
        score: Score the output when the recording carries ground truth.

    Returns:
        The outcome; a recording that cannot be annotated gives ``failed``, never an
        exception (``retryable`` says whether another attempt may succeed).
    """
    from rf_annotate_core.annotate import AnnotateOptions

    t0 = time.perf_counter()
    bag, out = Path(bag), Path(out)
    options = options if options is not None else AnnotateOptions(progress=False)
    try:
        if output_is_complete(out) and not force:
            return skipped_outcome(bag, out)
        clean_partials(out)
        summary = _annotate(bag, out, config, options, force)
        scores, note = _scores(bag, out) if score else (None, '')
    except RFAnnotateError as err:
        return Outcome.failure(bag, out, str(err), retryable=False,
                               seconds=time.perf_counter() - t0)
    except Exception as err:  # a crash (or a file system error) is reported, and retried
        return Outcome.failure(bag, out, f'{bag}: {type(err).__name__}: {err}', retryable=True,
                               seconds=time.perf_counter() - t0)
    return Outcome(str(bag), str(out), DONE, frames=summary.frames, tracks=summary.tracks,
                   tags=len(summary.tags), matched=len(summary.assignments),
                   seconds=time.perf_counter() - t0, recording_s=summary.recording_s,
                   scores=scores, note=note, lines=tuple(summary.lines()), worker=worker_name(),
                   peak_rss_mb=peak_rss_mb())


def _annotate(bag: Path, out: Path, config: Any, options: Any, force: bool) -> Any:
    from rf_annotate_core.annotate import annotate_bag

    if not (force and output_is_complete(out)):  # only a finished output is ever replaced
        return annotate_bag(bag, out, config, options)
    token = uuid.uuid4().hex[:8]
    staged = out.parent / f'.{out.name}.redo-{token}'
    summary = annotate_bag(bag, staged, config, options)
    old = out.parent / f'.{out.name}.old-{token}'
    try:
        os.replace(out, old)
    except OSError as err:
        shutil.rmtree(staged, ignore_errors=True)
        msg = f'Output directory {out} cannot be replaced ({err.strerror}); it is left as it was'
        raise OutputError(msg) from err
    os.replace(staged, out)
    shutil.rmtree(old, ignore_errors=True)
    return replace(summary, out=out)


def skipped_outcome(bag: str | Path, out: str | Path) -> Outcome:
    """The outcome of a recording whose output is complete: its counts read back from
    ``assignments.json``."""
    doc = _assignments(out)
    tags = doc.get('tags', [])
    return Outcome(str(bag), str(out), SKIPPED, frames=int(doc.get('frames', 0) or 0),
                   tracks=len(doc.get('tracks', [])), tags=len(tags),
                   matched=sum(1 for t in tags if t.get('track_id') is not None),
                   attempts=0, worker='')


def _scores(bag: Path, out: Path) -> tuple[dict[str, float | None] | None, str]:
    """Scores against the recording's ground truth, or None and why there are none; a
    ground truth that cannot be used leaves the output standing."""
    from rf_annotate_core import evaluation as ev

    if not (bag / 'ground_truth').is_dir():
        return None, ''
    try:
        scene = ev.evaluate_scene(out, ev.find_ground_truth(bag), bag=bag)
    except RFAnnotateError as err:
        return None, f'not scored: {err}'
    return {k: _num(v) for k, v in (('instance_recall', scene.instance_recall),
                                     ('matching_precision', scene.matching_precision),
                                     ('mask_f', scene.mask.f),
                                     ('boundary_f', scene.boundary.f))}, ''


def _num(v: float) -> float | None:
    return None if v != v else round(float(v), 4)

