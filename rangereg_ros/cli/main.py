"""
``rangereg``: one entry point, one module per subcommand.

Each subcommand module defines ``add_parser(subparsers)`` (returning its parser) and
``run(args) -> int``. Errors the user can fix (bad files, bad configuration, bad
arguments) end with exit status 2 and one readable line, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import List, Optional

from rangereg_ros.cli import CliError

SUBCOMMANDS = ['align', 'odometry', 'evaluate', 'simulate', 'play', 'motion']

EXIT_USAGE = 2


def _load(name: str):
    try:
        return importlib.import_module(f'rangereg_ros.cli.{name}')
    except ModuleNotFoundError as err:
        if err.name == f'rangereg_ros.cli.{name}':
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='rangereg', description='Range-scan registration: ICP variants, odometry over '
        'bags, evaluation, simulation and nonrigid motion analysis.')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    sub.required = True
    for name in SUBCOMMANDS:
        mod = _load(name)
        if mod is not None:
            p = mod.add_parser(sub)
            p.set_defaults(_run=mod.run)
    return parser


def user_errors():
    """Exception types reported as one line (exit 2) rather than a traceback."""
    from rangereg_ros.core.types import ConfigError, FileFormatError, RegistrationError
    return (CliError, ConfigError, FileFormatError, RegistrationError, ValueError, OSError)


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print('rangereg: interrupted', file=sys.stderr)
        return 130
    except user_errors() as err:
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
