"""Command-line tools over the core: ``rangereg <subcommand>``; the parts they share."""

from typing import Any, Dict, Iterable

import yaml


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def parse_sets(items: Iterable[str]) -> Dict[str, Any]:
    """
    ``--set KEY=VALUE`` items -> ``{key: value}``, each value parsed as YAML.

    As ROS's ``-p key:=value``: ``3`` is an int, ``0.5`` a float, ``true`` a bool,
    ``[a, b]`` a list, anything else a string (also when it is not valid YAML). The
    configuration schemas then coerce and check each value against the declared type.
    """
    out: Dict[str, Any] = {}
    for item in items or ():
        key, sep, value = item.partition('=')
        if not sep or not key.strip():
            raise CliError(f'--set expects KEY=VALUE, got {item!r}')
        try:
            out[key.strip()] = yaml.safe_load(value) if value.strip() else ''
        except yaml.YAMLError:
            out[key.strip()] = value.strip()
    return out
