"""
``rangereg``: one entry point, one module per subcommand.

Each subcommand module defines ``add_parser(subparsers)`` (returning its parser) and
``run(args) -> int``. Errors the user can fix (bad files, bad configuration, bad
arguments) end with exit status 2 and one readable line, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional

from rangereg_ros.cli import (align, CliError, evaluate, motion, odometry, play, simulate,
                              sweep)
from rangereg_ros.core.types import ConfigError, FileFormatError, RegistrationError

SUBCOMMANDS = {'align': align, 'odometry': odometry, 'evaluate': evaluate,
               'simulate': simulate, 'play': play, 'motion': motion, 'sweep': sweep}

EXIT_USAGE = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='rangereg', description='Range-scan registration: ICP variants, odometry over '
        'bags, evaluation, simulation and nonrigid motion analysis.')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True
    for mod in SUBCOMMANDS.values():
        p = mod.add_parser(sub)
        p.set_defaults(_run=mod.run)
    return parser


# Exception types reported as one line (exit 2) rather than a traceback.
USER_ERRORS = (CliError, ConfigError, FileFormatError, RegistrationError, ValueError, OSError)


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print('rangereg: interrupted', file=sys.stderr)
        return 130
    except USER_ERRORS as err:
        msg = str(err) or type(err).__name__
        if isinstance(err, OSError) and err.filename and err.strerror:
            msg = f'{err.filename}: {err.strerror}'
        print(f'rangereg {args.command}: error: {msg}', file=sys.stderr)
        return EXIT_USAGE


def _sub_main(name: str) -> int:
    return main([name] + sys.argv[1:])


def play_main() -> int:
    """Console script ``play`` (``ros2 run rangereg_ros play BAG``)."""
    return _sub_main('play')


def odometry_main() -> int:
    """Console script ``odometry``."""
    return _sub_main('odometry')


if __name__ == '__main__':
    sys.exit(main())
