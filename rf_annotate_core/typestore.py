"""The one loader of rf_annotate_msgs into a rosbags typestore.

Every tool and test gets its types here, so the `.msg` files in `msg_defs/msg` stay the
single source of truth for rosidl on a robot and for rosbags offline.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from rf_annotate_core.errors import RFAnnotateError

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

MSG_PACKAGE = 'rf_annotate_msgs'
TAG_READ = f'{MSG_PACKAGE}/msg/TagRead'
TAG_READ_ARRAY = f'{MSG_PACKAGE}/msg/TagReadArray'


def msg_dir() -> Path:
    """Directory holding the `.msg` files: the source tree, else the installed share/ copy."""
    here = Path(__file__).resolve().parent
    candidates = [here.parent / 'msg_defs' / 'msg']
    prefix = Path(__file__).resolve()
    for parent in prefix.parents:
        candidates.append(parent / 'share' / 'rf_annotate_ros' / 'msg_defs' / 'msg')
    for cand in candidates:
        if cand.is_dir() and any(cand.glob('*.msg')):
            return cand
    msg = f'No rf_annotate_msgs .msg files found (looked in {candidates[0]} and share/)'
    raise RFAnnotateError(msg)


def msg_files() -> list[Path]:
    """All `.msg` files of rf_annotate_msgs, sorted by name."""
    return sorted(msg_dir().glob('*.msg'))


def message_definitions() -> dict[str, str]:
    """Map of full type name (``pkg/msg/Name``) to its `.msg` text."""
    return {f'{MSG_PACKAGE}/msg/{p.stem}': p.read_text(encoding='utf-8') for p in msg_files()}


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """A ROS 2 Jazzy typestore with rf_annotate_msgs registered (cached)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in message_definitions().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store
