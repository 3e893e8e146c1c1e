"""Helpers of the batch tests that worker processes import by name (spawned workers import
the test directory from the parent's sys.path)."""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

from rf_annotate_core.batch import BatchItem, Outcome, TaskSpec


@dataclass(frozen=True)
class CrashingSpec(TaskSpec):
    """Kills its own worker process (SIGKILL) on recordings whose name starts with ``crash``,
    as an out-of-memory kill would; annotates the others as the batch does."""

    def run(self, item: BatchItem) -> Outcome:
        if item.bag.name.startswith('crash'):
            os.kill(os.getpid(), signal.SIGKILL)
        return super().run(item)


@dataclass(frozen=True)
class HangingSpec(TaskSpec):
    """Hangs (as on a stalled file system) on recordings whose name starts with ``hang``."""

    def run(self, item: BatchItem) -> Outcome:
        if item.bag.name.startswith('hang'):
            time.sleep(3600)
        return super().run(item)


def children_of(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path('/proc').glob('[0-9]*/stat'):
        try:
            fields = stat.read_text().rsplit(')', 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode()
    except OSError:
        return ''


def ray_task_workers() -> list[int]:
    """Ray worker processes running an annotation task (Ray names them after the task)."""
    return [int(p.parent.name) for p in Path('/proc').glob('[0-9]*/cmdline')
            if cmdline(int(p.parent.name)).startswith('ray::annotate_recording_task')]


def local_workers(driver: int) -> list[int]:
    """The batch's spawned worker processes under the driver process ``driver``."""
    return [p for p in children_of(driver) if 'spawn_main' in cmdline(p)]


def wait_for_partial(root: Path, timeout: float, alive: object) -> Path | None:
    """The first half-written output directory (``.NAME.partial-*``) to appear under
    ``root`` within ``timeout`` s, polling every 5 ms while ``alive()`` is true."""
    end = time.monotonic() + timeout
    while time.monotonic() < end and alive():  # type: ignore[operator]
        if root.is_dir():
            for p in root.iterdir():
                if '.partial-' in p.name:
                    return p
        time.sleep(0.005)
    return None
