"""Command-line tools over the core: ``rangereg <subcommand>``."""


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""
