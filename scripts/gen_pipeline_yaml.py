"""Regenerate rf_annotate_ros/config/pipeline.yaml from PipelineConfig's defaults and docs.

Run after changing a default of the pipeline: `.venv/bin/python scripts/gen_pipeline_yaml.py`.
A test fails when the file and the code disagree.
"""

from __future__ import annotations

import dataclasses
import json
import textwrap
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rf_annotate_core.pipeline import PipelineConfig
from rf_annotate_ros._node_utils import attribute_docs

OUT = Path(__file__).resolve().parent.parent / 'rf_annotate_ros' / 'config' / 'pipeline.yaml'
HEADER = """\
# Pipeline parameters shared by instance_registrar and matcher (generated from PipelineConfig
# by scripts/gen_pipeline_yaml.py). Give this file to both nodes: online and offline then give
# the same answer.
/**:
  ros__parameters:
    pipeline:
"""


def _scalar(v: Any) -> str:
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, str):
        return f"'{v}'" if (not v or v in ('true', 'false') or v[0] in '{[') else v
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, tuple | list):
        return '[' + ', '.join(_scalar(x) for x in v) + ']'
    return str(v)


def _lines(obj: Any, indent: int) -> list[str]:
    docs = attribute_docs(type(obj))
    pad = ' ' * indent
    out: list[str] = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        for line in textwrap.wrap(docs.get(f.name, ''), 96 - indent):
            out.append(f'{pad}# {line}')
        if dataclasses.is_dataclass(value):
            out.append(f'{pad}{f.name}:')
            out.extend(_lines(value, indent + 2))
        elif isinstance(value, Mapping):
            out.append(f"{pad}{f.name}: '{json.dumps(dict(value))}'")
        else:
            out.append(f'{pad}{f.name}: {_scalar(value)}')
    return out


def main() -> None:
    """Write the file."""
    OUT.write_text(HEADER + '\n'.join(_lines(PipelineConfig(), 6)) + '\n', encoding='utf-8')
    print(f'wrote {OUT}')


if __name__ == '__main__':
    main()
