"""The ``rf-annotate`` command: one sub-command per module in :mod:`rf_annotate_core.commands`.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``; heavy imports happen inside ``run`` so ``--help`` stays fast. A command
whose positional list may go on after options (``segment C1 D1 --intrinsics K C2 D2``) names
that list with ``parser.set_defaults(_intermixed='dest')``.
Library errors are caught here and printed as one ``ERROR:`` line with exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from rf_annotate_core.errors import RFAnnotateError

COMMANDS = ('simulate', 'annotate', 'batch', 'segment', 'evaluate', 'reader', 'play')
EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        print(f'ERROR: {message}', file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every available sub-command."""
    parser = _Parser(prog='rf-annotate',
                     description='RFID-supervised pixel-wise annotation of RGB-D recordings.')
    parser.add_argument('-v', '--verbose', action='store_true', help='debug logging')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND', parser_class=_Parser)
    sub.required = True
    for name in COMMANDS:
        try:
            module = importlib.import_module(f'rf_annotate_core.commands.{name}')
        except ModuleNotFoundError as err:
            if err.name != f'rf_annotate_core.commands.{name}':
                raise
            continue
        cmd = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse ``argv``; positionals left over after options join the command's
    ``_intermixed`` list (as strings, not through the argument's ``type``), anything else
    left over is refused as ``parse_args`` would."""
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        dest = getattr(args, '_intermixed', None)
        if dest is None or any(e.startswith('-') for e in extra):
            parser.error(f'unrecognized arguments: {" ".join(extra)}')
        getattr(args, dest).extend(extra)
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit status."""
    args = _parse(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format='%(levelname)s %(name)s: %(message)s')
    try:
        return int(args._run(args))
    except RFAnnotateError as err:
        print(f'ERROR: {err}', file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print('interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
