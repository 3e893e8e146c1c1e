"""Which recordings a batch holds and where each one's output goes."""

from __future__ import annotations

import glob
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from rf_annotate_core.errors import ConfigError
from rf_annotate_core.salvage import STORAGE_SUFFIXES

LIST_SUFFIXES = ('.txt', '.list')
"""A regular file with one of these suffixes names recordings, one path per line."""


@dataclass(frozen=True)
class BatchItem:
    """One recording of a batch and its output directory."""

    bag: Path
    out: Path

    @property
    def name(self) -> str:
        """The output directory's name."""
        return self.out.name


def output_name(bag: str | Path) -> str:
    """The output directory name of a recording: its folder's name, or a storage file's name
    without the suffix (``scene.mcap`` -> ``scene``)."""
    p = Path(str(bag).rstrip('/'))
    return p.stem if p.suffix in STORAGE_SUFFIXES and p.is_file() else p.name


def _is_list(path: Path) -> bool:
    return path.suffix in LIST_SUFFIXES and path.is_file()


def _read_list(path: Path) -> list[str]:
    """Paths in a list file (one per line; blank lines and ``#`` comments skipped), relative
    ones taken from the list's folder."""
    try:
        text = path.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as err:
        msg = f'Recording list {path} cannot be read ({err})'
        raise ConfigError(msg) from err
    out = []
    for line in text.splitlines():
        line = line.split('#', 1)[0].strip()
        if line:
            out.append(str(path.parent / line) if not Path(line).is_absolute() else line)
    return out


def expand_recordings(specs: Iterable[str | Path]) -> list[Path]:
    """Recordings named by paths, glob patterns (``'fleet/2026-12-*'``) and list files
    (``@todo.txt``, or any ``.txt`` / ``.list`` file), in the order given, each once.

    Raises:
        ConfigError: A path that does not exist, a pattern that matches nothing, a list that
            cannot be read, or no recording at all.
    """
    found: list[Path] = []
    for spec in specs:
        text = str(spec)
        if text.startswith('@') or _is_list(Path(text)):
            found.extend(expand_recordings(_read_list(Path(text.removeprefix('@')))))
        elif Path(text).exists():
            found.append(Path(text.rstrip('/') or text))
        elif glob.has_magic(text):
            matches = sorted(glob.glob(text))
            if not matches:
                msg = f'Recording pattern {text!r} matches nothing'
                raise ConfigError(msg)
            found.extend(Path(m) for m in matches)
        else:
            msg = f'Recording {text} does not exist'
            raise ConfigError(msg)
    unique = list(dict.fromkeys(found))
    if not unique:
        msg = 'No recordings given'
        raise ConfigError(msg)
    return unique


def plan_batch(recordings: Iterable[str | Path], out_root: str | Path) -> list[BatchItem]:
    """One :class:`BatchItem` per recording, its output ``OUT_ROOT/<name>``.

    Raises:
        ConfigError: Two recordings whose outputs would share a name.
    """
    root = Path(out_root)
    items = [BatchItem(Path(b), root / output_name(b)) for b in recordings]
    by_name: dict[str, Path] = {}
    for item in items:
        other = by_name.setdefault(item.name, item.bag)
        if other != item.bag:
            msg = (f'{other} and {item.bag} would both write {item.out}; give them different '
                   'names or annotate them into different --out-root folders')
            raise ConfigError(msg)
    return items
