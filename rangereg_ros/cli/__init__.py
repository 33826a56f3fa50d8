"""Command-line tools over the core: ``rangereg <subcommand>``."""
